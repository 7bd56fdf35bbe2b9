//! The stage state the emulators drive: the drivers' device model
//! (`allphotons_drivers::model::stage`), the same one the drivers' in-memory fakes run, here on
//! the emulator's clock (the time since it started).

pub use allphotons_drivers::model::stage::{Completion, Finished, StageModel, StageModelConfig};
