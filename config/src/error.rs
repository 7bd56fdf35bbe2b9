//! Errors and warnings found while validating a configuration file.

use std::fmt;
use std::path::PathBuf;

/// What kind of problem a [`ConfigError`] reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum ConfigErrorKind {
    /// The text is not valid TOML.
    Syntax,
    /// A key or section that the format does not know.
    UnknownKey,
    /// A required key is absent.
    MissingKey,
    /// A value of the wrong type (a string where a number belongs, ...).
    WrongType,
    /// A value of the right type that is not allowed (non-finite, non-physical, unknown name).
    InvalidValue,
    /// Keys that cannot be given together, or a key that the chosen variant does not use.
    Conflict,
}

/// One problem in a configuration file: which file, which key, and what was expected.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{}", self.render())]
pub struct ConfigError {
    /// The file the problem is in, as the caller named it.
    pub file: PathBuf,
    /// Dotted key path such as `medium.d1_mm`; empty for syntax errors.
    pub key: String,
    /// The kind of problem.
    pub kind: ConfigErrorKind,
    /// What is wrong and what is expected, e.g. `must be > 0 mm, got -3`.
    pub message: String,
}

impl ConfigError {
    pub(crate) fn new(
        file: impl Into<PathBuf>,
        key: impl Into<String>,
        kind: ConfigErrorKind,
        message: impl Into<String>,
    ) -> Self {
        Self {
            file: file.into(),
            key: key.into(),
            kind,
            message: message.into(),
        }
    }

    fn render(&self) -> String {
        if self.key.is_empty() {
            format!("{}: {}", self.file.display(), self.message)
        } else {
            format!("{}: {}: {}", self.file.display(), self.key, self.message)
        }
    }
}

/// Every problem found in one file; never empty when returned as an error.
///
/// Display lists the problems one per line.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{}", self.render())]
pub struct ConfigErrors(pub Vec<ConfigError>);

impl ConfigErrors {
    /// The individual problems, in the order they were found.
    pub fn errors(&self) -> &[ConfigError] {
        &self.0
    }

    /// Whether any problem concerns the dotted key path `key`.
    pub fn mentions_key(&self, key: &str) -> bool {
        self.0.iter().any(|e| e.key == key)
    }

    fn render(&self) -> String {
        self.0
            .iter()
            .map(ToString::to_string)
            .collect::<Vec<_>>()
            .join("\n")
    }
}

impl IntoIterator for ConfigErrors {
    type Item = ConfigError;
    type IntoIter = std::vec::IntoIter<ConfigError>;

    fn into_iter(self) -> Self::IntoIter {
        self.0.into_iter()
    }
}

/// Something legal but unusual, worth telling the operator about.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ConfigWarning {
    /// Dotted key path such as `medium.n_outside`.
    pub key: String,
    /// What is unusual, e.g. `1.5 is larger than medium.n = 1.4`.
    pub message: String,
}

impl fmt::Display for ConfigWarning {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.key, self.message)
    }
}
