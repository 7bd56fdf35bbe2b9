//! `allphotons bench charts --dir DIR`: the accuracy studies' charts drawn again from the CSVs
//! in DIR, without running the studies. Each CSV is read into a [`StudyTable`] and handed to
//! the same chart function the study calls on the table it has just written, so the charts in
//! `docs/bench` can be redrawn in seconds and the table -> series path is the one a run takes.

use std::path::{Path, PathBuf};

use crate::table::StudyTable;
use crate::{scatter, tags};

/// A study's CSV and the charts drawn from it.
type Redraw = fn(&StudyTable, &Path) -> anyhow::Result<()>;

/// Every CSV a study writes into docs/bench, with its charts' file names and the function
/// that draws them.
const STUDIES: [(&str, &[&str], Redraw); 8] = [
    (
        "pareto.csv",
        &["pareto_mu_s.png", "pareto_target.png"],
        scatter::pareto_charts,
    ),
    (
        "photons.csv",
        &["photons_mu_s.png", "photons_iou.png"],
        scatter::photons_charts,
    ),
    ("models.csv", &["models.png"], scatter::models_chart),
    ("tags_pareto.csv", &["tags_pareto.png"], |t, out| {
        tags::pareto_chart(t, tags::one_tag_crb()?, out)
    }),
    (
        "tags_photons.csv",
        &["tags_photons.png"],
        tags::photons_chart,
    ),
    (
        "tags_spacing.csv",
        &["tags_spacing.png"],
        tags::spacing_chart,
    ),
    ("tags_order.csv", &["tags_order.png"], tags::order_chart),
    (
        "tags_clutter.csv",
        &["tags_clutter.png"],
        tags::clutter_chart,
    ),
];

/// Draws the charts of every study CSV found in `dir` (PNG and SVG beside it); returns the
/// PNGs written. A folder without any of the CSVs is an error naming what was looked for.
pub fn charts(dir: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let mut written = Vec::new();
    for (csv, pngs, redraw) in STUDIES {
        let path = dir.join(csv);
        if !path.is_file() {
            continue;
        }
        let table = StudyTable::read_csv(&path)?;
        redraw(&table, dir)
            .map_err(|e| e.context(format!("{}: drawing its charts", path.display())))?;
        written.extend(pngs.iter().map(|p| dir.join(p)));
    }
    anyhow::ensure!(
        !written.is_empty(),
        "{}: none of the study CSVs ({}) is there",
        dir.display(),
        STUDIES.map(|s| s.0).join(", ")
    );
    Ok(written)
}
