//! The bench studies behind `allphotons bench`: speed figures (reconstruction, Monte Carlo,
//! localization, SPAD decoding, engine ingest, one throughput table), the scattering and tag
//! accuracy studies that write `docs/bench`, and the runs of the Python reference scripts they
//! are compared with.
//!
//! Each study takes a plain options struct (the `bench` flags of the same names; the command
//! line's clap structs live in the `allphotons` binary and convert into these) and prints its
//! report or writes its files. Nothing here is asserted in tests except the `bench tags --ci`
//! subset and the format of `bench scatter-pareto`'s outputs; no lab command depends on this
//! crate.

pub mod charts;
pub mod ingest;
pub mod localize;
pub mod reference;
pub mod scatter;
pub mod spad;
pub mod speed;
pub mod table;
pub mod tags;
pub mod throughput;
