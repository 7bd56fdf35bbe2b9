//! Helpers shared by the tests that start `allphotons serve` as a process.

use std::fs::File;
use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};

/// Spawns `cmd` (an `allphotons serve ...` command) with its stderr in `log`, and reads the
/// address it prints first (`listening on http://ADDR`). Panics with the log when the first
/// line is anything else.
pub fn spawn_listening(mut cmd: Command, log: &Path) -> (Child, String) {
    let mut child = cmd
        .env_remove("ALLPHOTONS_TOKEN")
        .stdout(Stdio::piped())
        .stderr(File::create(log).unwrap())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    match line.trim().strip_prefix("listening on ") {
        Some(base) => (child, base.to_owned()),
        None => {
            let _ = child.kill();
            let _ = child.wait();
            panic!(
                "first stdout line {line:?}; log: {}",
                std::fs::read_to_string(log).unwrap_or_default()
            )
        }
    }
}
