//! # isph
//!
//! Incompressible SPH (the projection method) whose time step is a bevy_ecs schedule.
//! This crate is the user-facing facade: the [`prelude`], and [`driver`], which runs a case
//! to disk the way the `isph` command does.
//!
//! Layout: `crates/sim_core` holds the data (components, resources, kernels, the cell grid,
//! the case format), `crates/systems` the scheduled systems in pipeline order, `crates/gpu`
//! the compute backends.

pub mod charts;
pub mod driver;
pub mod output;
pub mod study;

pub use gpu;
pub use sim_core;
pub use systems;

pub mod prelude {
    pub use crate::driver::{resume_case, run_case, ResumeOptions, RrdChoice, RunOptions};
    pub use bevy_ecs::prelude::*;
    pub use sim_core::prelude::*;
    pub use systems::prelude::*;
}
