//! ECS components. Particles and background cells are entities; between time steps these
//! components hold the state of every particle (spawn, inspect and output through them). During a
//! step the hot loops run on [`crate::resources::ParticleArrays`], a packed, cell-sorted copy
//! gathered at neighbour search and scattered back at output.

use crate::vector::Vector;
use bevy_ecs::prelude::*;
use serde::{Deserialize, Serialize};

#[derive(Component, Clone, Copy, Debug, Default, PartialEq)]
pub struct Position<V: Vector>(pub V);

#[derive(Component, Clone, Copy, Debug, Default, PartialEq)]
pub struct Velocity<V: Vector>(pub V);

/// Pressure in Pa.
#[derive(Component, Clone, Copy, Debug, Default, PartialEq)]
pub struct Pressure(pub f64);

/// Kernel-sum density in kg/m^3 (fluid and boundary neighbours).
#[derive(Component, Clone, Copy, Debug, Default, PartialEq)]
pub struct Density(pub f64);

/// Particle volume in m^D; mass is rest density times volume.
#[derive(Component, Clone, Copy, Debug, Default, PartialEq)]
pub struct Volume(pub f64);

/// What a particle is. Wall particles are the first boundary layer, dummy particles the
/// layers behind it that complete the kernel support of fluid near the wall.
#[derive(Component, Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum ParticleKind {
    Fluid,
    Wall,
    Dummy,
}

impl ParticleKind {
    #[inline]
    pub fn is_fluid(self) -> bool {
        self == ParticleKind::Fluid
    }
}

/// Unit normal of a boundary particle, pointing into the fluid.
#[derive(Component, Clone, Copy, Debug, Default, PartialEq)]
pub struct WallNormal<V: Vector>(pub V);

/// Set on fluid particles flagged as free surface (Dirichlet p = 0) at the last step.
#[derive(Component, Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct FreeSurface(pub bool);

/// Integer coordinate of a background cell (unused axes are 0 in 2D).
#[derive(Component, Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct CellCoord(pub [i32; 3]);

/// The particles a cell holds: a contiguous range of the cell-sorted particle arrays.
#[derive(Component, Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct CellParticles {
    pub first: u32,
    pub count: u32,
}

/// Occupancy class of a cell, rebuilt each step; the multigrid levels are built from it.
#[derive(Component, Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum CellClass {
    #[default]
    Empty,
    /// Holds at least one fluid particle.
    Fluid,
    /// Holds boundary particles and no fluid.
    Wall,
}
