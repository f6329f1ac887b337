//! Data of the ISPH framework: ECS components and resources, SPH kernels, the background-cell
//! grid, sparse-matrix storage, and the case format with its validation and overrides.

pub mod case;
pub mod components;
pub mod error;
pub mod grid;
pub mod kernel;
pub mod linalg;
pub mod matrix_market;
pub mod overrides;
pub mod resources;
pub mod vector;

pub mod prelude {
    pub use crate::case::*;
    pub use crate::components::*;
    pub use crate::error::CaseError;
    pub use crate::grid::CellGrid;
    pub use crate::kernel::WendlandC2;
    pub use crate::linalg::CsrMatrix;
    pub use crate::resources::*;
    pub use crate::vector::{solve_small, Vector};
    pub use glam::{DVec2, DVec3};
}
