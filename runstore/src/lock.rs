//! `writer.lock`: the advisory lock a run's writer holds while the run is live (issue 13).
//!
//! The [`super::RunWriter`] creates `writer.lock` in the run folder before the first manifest,
//! takes an exclusive lock on it (`flock` on Unix, through `std::fs::File::lock`) and writes its
//! process id into it; the lock goes with the writer (finish, drop, or the process's death,
//! SIGKILL included, since the kernel releases it). `recover` takes the same lock and refuses
//! while another process holds it; `list` probes it with a shared lock it drops at once.
//! A run written before the lock existed has no `writer.lock`: no writer holds it.

use std::fs::{self, File, OpenOptions, TryLockError};
use std::io::Write;
use std::path::Path;

use super::error::RunStoreError;
use super::manifest::{folder_name, store_of};

/// The lock's file name inside a run folder.
pub const LOCK_FILE: &str = "writer.lock";

/// Creates `writer.lock` in the fresh run folder `dir` and locks it for the writer, waiting for
/// a probe that holds it for a moment; the pid goes into the file.
pub(super) fn hold_for_writer(dir: &Path) -> Result<File, RunStoreError> {
    let path = dir.join(LOCK_FILE);
    let root = store_of(dir);
    let write_error = |e| RunStoreError::write(root, &path, e);
    let mut file = OpenOptions::new()
        .create(true)
        .truncate(false)
        .read(true)
        .write(true)
        .open(&path)
        .map_err(write_error)?;
    file.lock().map_err(write_error)?;
    file.set_len(0)
        .and_then(|()| writeln!(file, "{}", std::process::id()))
        .and_then(|()| file.sync_all())
        .map_err(write_error)?;
    Ok(file)
}

/// Takes the run's lock for a repair (recover). `Ok(None)`: the run has no lock file (written
/// before locks existed). A lock another process holds is [`RunStoreError::Locked`] with the
/// pid it recorded.
pub(super) fn hold_for_repair(dir: &Path) -> Result<Option<File>, RunStoreError> {
    let path = dir.join(LOCK_FILE);
    let root = store_of(dir);
    let file = match OpenOptions::new().read(true).write(true).open(&path) {
        Ok(file) => file,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(RunStoreError::read(root, &path, e)),
    };
    match file.try_lock() {
        Ok(()) => Ok(Some(file)),
        Err(TryLockError::WouldBlock) => Err(RunStoreError::Locked {
            run_id: folder_name(dir),
            pid: recorded_pid(dir),
        }),
        Err(TryLockError::Error(e)) => Err(RunStoreError::read(root, &path, e)),
    }
}

/// Whether a live process holds the run's writer lock (`false` without a lock file or when
/// the lock cannot be probed).
pub fn writer_alive(dir: &Path) -> bool {
    let Ok(file) = File::open(dir.join(LOCK_FILE)) else {
        return false;
    };
    // The shared lock is dropped with the file at once.
    matches!(file.try_lock_shared(), Err(TryLockError::WouldBlock))
}

/// The pid the writer wrote into `writer.lock`.
pub fn recorded_pid(dir: &Path) -> Option<u32> {
    fs::read_to_string(dir.join(LOCK_FILE))
        .ok()?
        .trim()
        .parse()
        .ok()
}
