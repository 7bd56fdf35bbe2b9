//! Replay data (to come).
