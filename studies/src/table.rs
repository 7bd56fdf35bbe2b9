//! [`StudyTable`]: the one table type of the studies. A study pushes its rows once; the table
//! writes the CSV (the columns' names, each cell as the study formatted it), the markdown
//! tables (headings and cell text chosen per table) and the (x, y) series its charts take.
//! A CSV read back ([`StudyTable::read_csv`]) gives the same series, so a study's charts can
//! be drawn again from its CSV alone (`bench charts`).

use std::fmt::Write as _;
use std::path::Path;

use anyhow::Context;

/// A column: its CSV name and the unit of its values (empty for text and plain numbers).
#[derive(Clone, Debug, PartialEq)]
pub struct Column {
    /// The CSV header name.
    pub name: String,
    /// Unit of the values, e.g. `s` or `m`; empty where there is none.
    pub unit: String,
}

/// One cell: its value (NaN where it is not a number) and its CSV text.
#[derive(Clone, Debug, PartialEq)]
pub struct Cell {
    /// The number, at full precision (NaN for text).
    pub value: f64,
    /// The text written into the CSV.
    pub text: String,
    /// Written between double quotes (text that may hold commas).
    pub quoted: bool,
}

impl Cell {
    /// A number written as `text`.
    pub fn num(value: f64, text: String) -> Self {
        Cell {
            value,
            text,
            quoted: false,
        }
    }

    /// Text, written as it is (it must hold no comma).
    pub fn text(text: impl Into<String>) -> Self {
        let text = text.into();
        Cell {
            value: text.parse().unwrap_or(f64::NAN),
            text,
            quoted: false,
        }
    }

    /// Text written between double quotes, its own double quotes turned into single ones.
    pub fn quoted(text: &str) -> Self {
        Cell {
            value: f64::NAN,
            text: text.replace('"', "'"),
            quoted: true,
        }
    }

    /// An empty cell (a value that does not exist).
    pub fn empty() -> Self {
        Cell {
            value: f64::NAN,
            text: String::new(),
            quoted: false,
        }
    }
}

/// A study's table: named columns with units, and rows of cells.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct StudyTable {
    columns: Vec<Column>,
    rows: Vec<Vec<Cell>>,
}

/// How a markdown column writes a row's cell.
pub type CellText<'f> = dyn Fn(&Row<'_>) -> String + 'f;

/// One row of a [`StudyTable`], read by column name.
#[derive(Clone, Copy, Debug)]
pub struct Row<'a> {
    table: &'a StudyTable,
    /// The row's index in the table.
    pub index: usize,
}

impl<'a> Row<'a> {
    fn cell(&self, column: &str) -> &'a Cell {
        let c = self.table.index_of(column).unwrap_or_else(|| {
            panic!(
                "no column {column:?} in the table (columns: {:?})",
                self.table.names()
            )
        });
        &self.table.rows[self.index][c]
    }

    /// The value in `column` (NaN for text or an empty cell).
    ///
    /// # Panics
    /// If the table has no such column (a study asking for a column it did not make).
    pub fn value(&self, column: &str) -> f64 {
        self.cell(column).value
    }

    /// The CSV text in `column`.
    ///
    /// # Panics
    /// If the table has no such column.
    pub fn text(&self, column: &str) -> &'a str {
        &self.cell(column).text
    }
}

impl StudyTable {
    /// A table with these (name, unit) columns and no rows.
    pub fn new(columns: &[(&str, &str)]) -> Self {
        StudyTable {
            columns: columns
                .iter()
                .map(|(n, u)| Column {
                    name: (*n).to_owned(),
                    unit: (*u).to_owned(),
                })
                .collect(),
            rows: Vec::new(),
        }
    }

    /// The columns.
    pub fn columns(&self) -> &[Column] {
        &self.columns
    }

    fn names(&self) -> Vec<&str> {
        self.columns.iter().map(|c| c.name.as_str()).collect()
    }

    fn index_of(&self, column: &str) -> Option<usize> {
        self.columns.iter().position(|c| c.name == column)
    }

    /// Whether the table has a column of this name.
    pub fn has(&self, column: &str) -> bool {
        self.index_of(column).is_some()
    }

    /// Adds a row.
    ///
    /// # Panics
    /// If the row has not one cell per column (a study's own mistake, not an input's).
    pub fn push(&mut self, cells: Vec<Cell>) {
        assert_eq!(
            cells.len(),
            self.columns.len(),
            "a row of {} cells for the {} columns {:?}",
            cells.len(),
            self.columns.len(),
            self.names()
        );
        self.rows.push(cells);
    }

    /// The rows, in the order pushed.
    pub fn rows(&self) -> impl Iterator<Item = Row<'_>> {
        (0..self.rows.len()).map(move |index| Row { table: self, index })
    }

    /// The number of rows.
    pub fn len(&self) -> usize {
        self.rows.len()
    }

    /// Whether the table has no rows.
    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }

    /// The CSV: a header of the column names, then one line per row.
    pub fn to_csv(&self) -> String {
        let mut s = self.names().join(",");
        s.push('\n');
        for row in &self.rows {
            let cells: Vec<String> = row
                .iter()
                .map(|c| {
                    if c.quoted {
                        format!("\"{}\"", c.text)
                    } else {
                        c.text.clone()
                    }
                })
                .collect();
            s.push_str(&cells.join(","));
            s.push('\n');
        }
        s
    }

    /// Writes [`StudyTable::to_csv`] to `path`.
    pub fn write_csv(&self, path: &Path) -> anyhow::Result<()> {
        std::fs::write(path, self.to_csv()).with_context(|| format!("writing {}", path.display()))
    }

    /// Reads a CSV this type wrote: the header's names become the columns (without units),
    /// each field a cell (a number where it parses as one; double-quoted fields may hold
    /// commas).
    pub fn read_csv(path: &Path) -> anyhow::Result<Self> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let mut lines = text.lines().enumerate();
        let (_, header) = lines
            .next()
            .with_context(|| format!("{}: empty file, no header line", path.display()))?;
        let names: Vec<&str> = header.split(',').collect();
        let mut table = StudyTable::new(&names.iter().map(|n| (*n, "")).collect::<Vec<_>>());
        for (k, line) in lines {
            if line.is_empty() {
                continue;
            }
            let cells = split_csv_line(line);
            anyhow::ensure!(
                cells.len() == names.len(),
                "{}: line {} has {} fields, the header {}",
                path.display(),
                k + 1,
                cells.len(),
                names.len()
            );
            table.rows.push(cells);
        }
        Ok(table)
    }

    /// The (x, y) values of the columns `x` and `y` in the rows where `keep` holds.
    ///
    /// # Panics
    /// If the table has no such columns.
    pub fn series(&self, x: &str, y: &str, keep: impl Fn(&Row<'_>) -> bool) -> Vec<(f64, f64)> {
        self.rows()
            .filter(|r| keep(r))
            .map(|r| (r.value(x), r.value(y)))
            .collect()
    }

    /// A markdown table of the rows where `keep` holds: one column per (heading, cell text).
    pub fn markdown(
        &self,
        columns: &[(&str, &CellText<'_>)],
        keep: impl Fn(&Row<'_>) -> bool,
    ) -> String {
        let mut s = String::from("|");
        for (h, _) in columns {
            let _ = write!(s, " {h} |");
        }
        s.push_str("\n|");
        s.push_str(&"---|".repeat(columns.len()));
        s.push('\n');
        for r in self.rows().filter(|r| keep(r)) {
            s.push('|');
            for (_, cell) in columns {
                let _ = write!(s, " {} |", cell(&r));
            }
            s.push('\n');
        }
        s
    }
}

fn split_csv_line(line: &str) -> Vec<Cell> {
    let mut cells = Vec::new();
    let mut rest = line;
    loop {
        if let Some(quoted) = rest.strip_prefix('"') {
            let end = quoted.find('"').unwrap_or(quoted.len());
            cells.push(Cell::quoted(&quoted[..end]));
            rest = quoted.get(end + 1..).unwrap_or("");
            match rest.strip_prefix(',') {
                Some(r) => rest = r,
                None => break,
            }
        } else {
            match rest.split_once(',') {
                Some((field, r)) => {
                    cells.push(Cell::text(field));
                    rest = r;
                }
                None => {
                    cells.push(Cell::text(rest));
                    break;
                }
            }
        }
    }
    cells
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> StudyTable {
        let mut t = StudyTable::new(&[("method", ""), ("time_s", "s"), ("flags", "")]);
        t.push(vec![
            Cell::text("omp"),
            Cell::num(0.123456, format!("{:.4}", 0.123456)),
            Cell::quoted("a, \"b\""),
        ]);
        t.push(vec![Cell::text("nnls"), Cell::empty(), Cell::quoted("")]);
        t
    }

    #[test]
    fn csv_round_trip_keeps_text_and_gives_the_same_series() {
        let t = sample();
        let csv = t.to_csv();
        assert_eq!(
            csv,
            "method,time_s,flags\nomp,0.1235,\"a, 'b'\"\nnnls,,\"\"\n"
        );
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.csv");
        t.write_csv(&path).unwrap();
        let back = StudyTable::read_csv(&path).unwrap();
        assert_eq!(back.to_csv(), csv);
        let s = back.series("time_s", "time_s", |r| r.text("method") == "omp");
        assert_eq!(s, vec![(0.1235, 0.1235)]);
        assert_eq!(back.rows().nth(1).unwrap().text("flags"), "");
        assert!(back.rows().nth(1).unwrap().value("time_s").is_nan());
        assert_eq!(t.columns()[1].unit, "s");
    }

    #[test]
    fn markdown_has_header_rule_and_kept_rows() {
        let t = sample();
        let md = t.markdown(
            &[
                ("method", &|r: &Row<'_>| r.text("method").to_owned()),
                ("time ms", &|r: &Row<'_>| {
                    format!("{:.1}", r.value("time_s") * 1e3)
                }),
            ],
            |r| r.value("time_s").is_finite(),
        );
        assert_eq!(md, "| method | time ms |\n|---|---|\n| omp | 123.5 |\n");
    }

    #[test]
    fn a_short_line_is_named_with_its_file_and_line() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bad.csv");
        std::fs::write(&path, "a,b\n1,2\n3\n").unwrap();
        let e = StudyTable::read_csv(&path).unwrap_err().to_string();
        assert!(
            e.contains("bad.csv: line 3 has 1 fields, the header 2"),
            "{e}"
        );
    }
}
