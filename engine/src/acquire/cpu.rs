//! CPU time of the calling thread, for the ingest benchmark's per-thread costs (a figure that
//! holds when other work shares the machine, unlike frames per wall-clock second).

/// Seconds the calling thread has run on a CPU, from Linux's `/proc/thread-self/schedstat`
/// (nanoseconds); None where that file does not exist.
pub fn thread_cpu_s() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    let ns: u64 = s.split_whitespace().next()?.parse().ok()?;
    Some(ns as f64 * 1e-9)
}

/// CPU seconds spent by each thread of one acquisition (None where not measurable).
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct ThreadCpu {
    /// The session thread: run records, live posts, laser status.
    pub session_s: Option<f64>,
    /// The ingest thread: camera reads and histograms.
    pub ingest_s: Option<f64>,
    /// The live reconstruction worker.
    pub live_s: Option<f64>,
}

/// The CPU seconds since `start` (a [`thread_cpu_s`] reading on the same thread).
pub fn since(start: Option<f64>) -> Option<f64> {
    Some(thread_cpu_s()? - start?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Instant;

    #[test]
    fn a_busy_thread_accrues_cpu_time_and_a_sleeping_one_does_not() {
        let Some(t0) = thread_cpu_s() else {
            return; // not Linux: nothing to measure
        };
        let wall = Instant::now();
        let mut x = 1u64;
        while wall.elapsed().as_millis() < 60 {
            x = x.wrapping_mul(6364136223846793005).wrapping_add(1);
        }
        std::hint::black_box(x);
        let busy = since(Some(t0)).expect("measured above");
        let w = wall.elapsed().as_secs_f64();
        // On CPU at most the wall time; at least a tenth of it even on a loaded machine.
        assert!(busy <= w + 1e-3 && busy > 0.1 * w, "busy {busy} s in {w} s");
        let t1 = thread_cpu_s().expect("measured above");
        std::thread::sleep(std::time::Duration::from_millis(60));
        let asleep = since(Some(t1)).expect("measured above");
        assert!(asleep < 0.01, "{asleep} s on CPU while asleep");
    }
}
