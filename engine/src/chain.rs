//! An error with its causes on one line, as the engine's messages carry them.
//!
//! The engine's error enums put a cause into their own message instead of returning it as a
//! `source` (so `{e}` and `{e:#}` read the same); a cause that has causes of its own (the run
//! store's write errors, the acquisition's store errors) is written with them, each after
//! `": "`, which is how `anyhow` writes a chain with `{:#}`.

use std::error::Error;
use std::fmt;

/// `error`, then each of its sources after `": "`.
pub(crate) struct Chain<'a>(pub(crate) &'a (dyn Error + 'static));

impl fmt::Display for Chain<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.0)?;
        let mut cause = self.0.source();
        while let Some(c) = cause {
            write!(f, ": {c}")?;
            cause = c.source();
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::Chain;

    #[derive(Debug, thiserror::Error)]
    #[error("outer")]
    struct Outer(#[source] std::io::Error);

    #[test]
    fn a_chain_reads_as_anyhow_writes_it() {
        let e = Outer(std::io::Error::other("inner"));
        assert_eq!(Chain(&e).to_string(), "outer: inner");
        assert_eq!(
            Chain(&e).to_string(),
            format!("{:#}", anyhow::Error::new(e))
        );
    }
}
