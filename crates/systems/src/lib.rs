//! The scheduled systems of the ISPH time step, in pipeline order. One step is one run of the
//! [`Simulation`]'s bevy_ecs schedule:
//!
//! ```text
//! NeighbourSearch -> Forces -> Predictor -> PpeAssembly -> PressureSolve -> Corrector -> Output
//! ```
//!
//! Each physics system is one file; it is registered by one line in [`Simulation::new`]
//! (or, for a user's force, one call of [`Simulation::add_force_system`]). The schedule holds
//! only what the case uses: `scheme: Wcsph(..)` puts the equation of state and the
//! continuity equation ([`wcsph`]) where the PPE assembly and the pressure solve are, and
//! gravity, viscosity, shifting and the closed-form error systems ([`analytic`]) are left
//! out of a case that does not need them.

pub mod analytic;
pub mod corrector;
pub mod device_stages;
pub mod fault;
pub mod forces;
pub mod free_surface;
pub mod kick_drift_kick;
pub mod lind2012_shifting;
pub mod neighbour_search;
pub mod output;
pub mod ppe_assembly;
pub mod predictor;
pub mod pressure_solve;
pub mod setup;
pub mod solver;
pub mod stability;
pub mod summary;
pub mod time_step;
pub mod wcsph;

use bevy_ecs::prelude::*;
use bevy_ecs::schedule::{LogLevel, ScheduleBuildSettings};
use bevy_ecs::system::ScheduleSystem;
use gpu::Backend;
use sim_core::prelude::*;

/// The stages of one time step, chained in this order.
#[derive(SystemSet, Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum SimSet {
    /// Prescribed motion of boundary particles (gates, pistons, paddles): systems here set
    /// the `Position` and `Velocity` components of the walls they move, before the gather.
    Kinematics,
    /// Gather components into cell-sorted arrays, update cells, build the neighbour list.
    NeighbourSearch,
    /// Non-pressure accelerations (gravity, viscosity, user forces), in registration order.
    Forces,
    /// Adaptive dt and the intermediate velocity u*.
    Predictor,
    /// Free-surface detection and the PPE matrix and right-hand side.
    PpeAssembly,
    /// The linear solve for the pressure.
    PressureSolve,
    /// Pressure-gradient correction, position update, shifting, wall guard.
    Corrector,
    /// Clock, diagnostics, probes, and the scatter back to the components.
    Output,
}

/// Force systems run one after another in the order they were added, so that results do not
/// depend on scheduling (and the schedule has no ambiguities).
#[derive(SystemSet, Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct ForceSlot(pub u32);

/// Kinematic systems run one after another in the order they were added.
#[derive(SystemSet, Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct KinematicSlot(pub u32);

/// User output systems run after the built-in output chain, one after another.
#[derive(SystemSet, Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct OutputSlot(pub u32);

impl OutputSlot {
    /// The built-in output chain (clock, diagnostics, probes, scatter).
    pub const SCATTER: OutputSlot = OutputSlot(u32::MAX);
}

/// A world and its time-step schedule.
pub struct Simulation {
    pub world: World,
    pub schedule: Schedule,
    pub dimension: usize,
    pub particle_counts: ParticleCounts,
    force_slots: u32,
    kinematic_systems: u32,
    output_systems: u32,
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct ParticleCounts {
    pub fluid: usize,
    pub wall: usize,
    pub dummy: usize,
}

impl ParticleCounts {
    pub fn total(&self) -> usize {
        self.fluid + self.wall + self.dummy
    }
}

impl Simulation {
    /// Build the world and schedule of a validated case. Systems that the case does not use
    /// (viscosity off, no shifting) are not in the schedule at all.
    ///
    /// Panics when the case asks for `backend: Gpu` and no GPU adapter exists; the command
    /// line uses [`Simulation::try_new`], which returns that as an error.
    pub fn new(case: &Case) -> Self {
        Self::try_new(case).unwrap_or_else(|e| panic!("backend: {e}"))
    }

    /// As [`Simulation::new`], with the compute backend of the case's `backend` key: an
    /// error when `Gpu` was asked for and no adapter exists.
    pub fn try_new(case: &Case) -> Result<Self, gpu::GpuError> {
        let backend = Backend::choose(case.backend)?;
        Ok(Self::with_backend(case, backend))
    }

    /// As [`Simulation::new`] on a given backend. With a GPU backend the pressure solve runs
    /// on its device ([`solver::device::DeviceSolver`]).
    pub fn with_backend(case: &Case, backend: Backend) -> Self {
        match case.dimension {
            2 => Self::build::<DVec2>(case, backend),
            _ => Self::build::<DVec3>(case, backend),
        }
    }

    fn build<V: Vector>(case: &Case, backend: Backend) -> Self {
        use fault::no_fault;
        let mut world = World::new();
        let (fluid, wall, dummy) = setup::populate_world::<V>(&mut world, case);
        let pressure_solver: Box<dyn solver::PressureSolver> = match backend.device() {
            Some(ctx) => {
                let mut solver = solver::device::DeviceSolver::from_choice(ctx, &case.solver);
                solver.pcg.spmv_layout = case.gpu.spmv;
                solver.pcg.operator = case.gpu.operator;
                solver.pcg.galerkin_on_device =
                    case.gpu.galerkin == sim_core::case::StagePlace::Device;
                solver.pcg.refine_on_device =
                    case.gpu.refinement == sim_core::case::StagePlace::Device;
                Box::new(solver)
            }
            None => solver::solver_from_choice(&case.solver),
        };
        if let Some(ctx) = backend.device() {
            // Each stage's share of what crosses the host link and of the device's time
            // (gpu_bench reports them).
            world.insert_resource(StageTimers::with_device(DeviceCounter(
                std::sync::Arc::new(move || {
                    let t = ctx.transferred();
                    DeviceCount {
                        link_bytes: [t.to_device_bytes, t.to_host_bytes],
                        wait_s: ctx.device_wait_s(),
                    }
                }),
            )));
        }
        if case.gpu.reads_list_on_device() {
            backend.keep_neighbour_lists();
        }
        world.insert_resource(backend);
        world.insert_resource(case.gpu);
        world.init_resource::<kick_drift_kick::CarriedPressure>();
        world.insert_resource(ppe_assembly::PpeDumpRequest::default());
        world.insert_resource(ppe_assembly::PpeSnapshot::default());
        world.insert_resource(pressure_solve::PressureSolverRes(pressure_solver));
        let mut schedule = Schedule::default();
        schedule.set_build_settings(ScheduleBuildSettings {
            ambiguity_detection: LogLevel::Error,
            ..Default::default()
        });
        schedule.configure_sets(
            (
                SimSet::Kinematics,
                SimSet::NeighbourSearch,
                SimSet::Forces,
                SimSet::Predictor,
                SimSet::PpeAssembly,
                SimSet::PressureSolve,
                SimSet::Corrector,
                SimSet::Output,
            )
                .chain(),
        );
        schedule.add_systems(
            (
                neighbour_search::gather_particles::<V>,
                neighbour_search::update_cells::<V>,
                neighbour_search::build_neighbour_list::<V>,
            )
                .chain()
                .distributive_run_if(no_fault)
                .in_set(SimSet::NeighbourSearch),
        );
        schedule.add_systems(
            forces::reset_accelerations::<V>
                .before(ForceSlot(0))
                .run_if(no_fault)
                .in_set(SimSet::Forces),
        );
        schedule.add_systems(
            (
                time_step::choose_time_step::<V>,
                predictor::predict_velocity::<V>,
            )
                .chain()
                .distributive_run_if(no_fault)
                .in_set(SimSet::Predictor),
        );
        // Velocity Verlet for the projection step: the first half kick and the drift after
        // the predictor, then a neighbour search at the drifted positions before the PPE.
        if case.scheme == Scheme::Isph && case.time.integrator == Integrator::KickDriftKick {
            schedule.add_systems(
                kick_drift_kick::half_kick_and_drift::<V>
                    .after(predictor::predict_velocity::<V>)
                    .run_if(no_fault)
                    .in_set(SimSet::Predictor),
            );
            schedule.add_systems(
                (
                    kick_drift_kick::resort_after_drift::<V>,
                    neighbour_search::update_cells::<V>,
                    neighbour_search::build_neighbour_list::<V>,
                )
                    .chain()
                    .distributive_run_if(no_fault)
                    .before(free_surface::detect_free_surface::<V>)
                    .in_set(SimSet::PpeAssembly),
            );
        }
        let shifting_on = case.shifting.is_some();
        world.insert_resource(stability::SpeedLimit::from_case(case));
        match case.scheme {
            // The projection method: free surface, PPE, pressure solve, corrector.
            Scheme::Isph => {
                schedule.add_systems(
                    (
                        free_surface::detect_free_surface::<V>,
                        ppe_assembly::assemble_ppe::<V>,
                        ppe_assembly::snapshot_ppe::<V>,
                    )
                        .chain()
                        .distributive_run_if(no_fault)
                        .in_set(SimSet::PpeAssembly),
                );
                schedule.add_systems(
                    pressure_solve::solve_pressure::<V>
                        .run_if(no_fault)
                        .in_set(SimSet::PressureSolve),
                );
                schedule.add_systems(
                    (
                        corrector::correct_velocity_and_position::<V>,
                        corrector::guard_walls::<V>,
                        stability::check_speed::<V>,
                    )
                        .chain()
                        .distributive_run_if(no_fault)
                        .in_set(SimSet::Corrector),
                );
            }
            // Weakly compressible: the equation of state replaces the PPE and its solve, and
            // the continuity equation follows the shared corrector (see `wcsph`). The
            // free-surface flags are needed only by shifting.
            Scheme::Wcsph { .. } => {
                if shifting_on {
                    schedule.add_systems(
                        free_surface::detect_free_surface::<V>
                            .before(wcsph::equation_of_state::<V>)
                            .run_if(no_fault)
                            .in_set(SimSet::PpeAssembly),
                    );
                }
                schedule.add_systems(
                    wcsph::equation_of_state::<V>
                        .run_if(no_fault)
                        .in_set(SimSet::PpeAssembly),
                );
                schedule.add_systems(
                    (
                        corrector::correct_velocity_and_position::<V>,
                        wcsph::continuity::<V>,
                        corrector::guard_walls::<V>,
                        stability::check_speed::<V>,
                    )
                        .chain()
                        .distributive_run_if(no_fault)
                        .in_set(SimSet::Corrector),
                );
            }
        }
        // Shifting, only where the case asks for it: after the position update (and the
        // density update under WCSPH), before the wall guard.
        if shifting_on {
            schedule.add_systems(
                lind2012_shifting::shift_particles::<V>
                    .after(corrector::correct_velocity_and_position::<V>)
                    .after(wcsph::continuity::<V>)
                    .before(corrector::guard_walls::<V>)
                    .run_if(no_fault)
                    .in_set(SimSet::Corrector),
            );
        }
        schedule.add_systems(
            (
                output::advance_clock,
                output::record_diagnostics::<V>,
                output::sample_probes::<V>,
                output::scatter_particles::<V>,
            )
                .chain()
                .distributive_run_if(no_fault)
                .in_set(OutputSlot::SCATTER)
                .in_set(SimSet::Output),
        );
        let mut sim = Simulation {
            world,
            schedule,
            dimension: V::DIM,
            particle_counts: ParticleCounts { fluid, wall, dummy },
            force_slots: 0,
            kinematic_systems: 0,
            output_systems: 0,
        };
        // Built-in forces: one line each, and only those the case uses.
        if case.gravity_m_s2.iter().any(|g| *g != 0.0) {
            sim.add_force_system(forces::gravity::apply_gravity::<V>);
        }
        if case.viscosity && case.effective_viscosity_m2_s() > 0.0 {
            sim.add_force_system(forces::morris1997_viscosity::apply_viscosity::<V>);
        }
        // Errors against closed forms, where the case has one.
        if let Some(reference) = analytic::TaylorGreenReference::from_case(case) {
            sim.world.insert_resource(reference);
            sim.add_output_system(analytic::taylor_green_error);
        }
        sim
    }

    /// Register a force system: it runs in [`SimSet::Forces`] after every force added before
    /// it, and adds to `ParticleArrays::acceleration`.
    pub fn add_force_system<M>(&mut self, system: impl IntoScheduleConfigs<ScheduleSystem, M>) {
        let n = self.force_slots;
        self.add_in_slot(
            system,
            ForceSlot(n),
            SimSet::Forces,
            n.checked_sub(1).map(ForceSlot),
        );
        self.force_slots += 1;
    }

    /// Register a kinematic system: it runs in [`SimSet::Kinematics`] at the start of every
    /// step (after every kinematic system added before it) and moves boundary particles by
    /// writing their `Position` and `Velocity` components (the wall velocity enters the
    /// pressure boundary condition).
    pub fn add_kinematic_system<M>(&mut self, system: impl IntoScheduleConfigs<ScheduleSystem, M>) {
        let n = self.kinematic_systems;
        let previous = n.checked_sub(1).map(KinematicSlot);
        self.add_in_slot(system, KinematicSlot(n), SimSet::Kinematics, previous);
        self.kinematic_systems += 1;
    }

    /// Register an output system: it runs at the end of every step, after the scatter back
    /// to the components (in registration order), and sees the final state of the step in
    /// `ParticleArrays`. Systems that log their own fields to the outputs go here
    /// ([`sim_core::resources::ParticleFields`]).
    pub fn add_output_system<M>(&mut self, system: impl IntoScheduleConfigs<ScheduleSystem, M>) {
        let n = self.output_systems;
        let previous = n.checked_sub(1).map_or(OutputSlot::SCATTER, OutputSlot);
        self.add_in_slot(system, OutputSlot(n), SimSet::Output, Some(previous));
        self.output_systems += 1;
    }

    /// Put `system` in its own `slot` inside `stage`, after the slot registered before it:
    /// systems added by users run in registration order, so the schedule has no ambiguities.
    fn add_in_slot<M, S: SystemSet + Copy>(
        &mut self,
        system: impl IntoScheduleConfigs<ScheduleSystem, M>,
        slot: S,
        stage: SimSet,
        previous: Option<S>,
    ) {
        self.schedule
            .add_systems(system.in_set(slot).run_if(fault::no_fault));
        self.schedule.configure_sets(slot.in_set(stage));
        if let Some(previous) = previous {
            self.schedule.configure_sets(slot.after(previous));
        }
    }

    /// Add boundary particles (a gate, an obstacle): one entity each with the given kind
    /// (`Wall` for the layer the fluid touches, `Dummy` behind it) and unit normal into the
    /// fluid, at rest, with the case's particle volume. Returns the entities, for the
    /// kinematic system that moves them.
    pub fn add_boundary_particles<V: Vector>(
        &mut self,
        particles: &[(V, ParticleKind, V)],
    ) -> Vec<Entity> {
        let params = self.world.resource::<SimParams<V>>();
        let (volume, rho0) = (params.particle_volume_m, params.rest_density_kg_m3);
        let entities: Vec<Entity> = self
            .world
            .spawn_batch(
                particles
                    .iter()
                    .map(move |&(p, kind, n)| setup::boundary_bundle(p, kind, n, volume, rho0)),
            )
            .collect();
        for (_, kind, _) in particles {
            match kind {
                ParticleKind::Wall => self.particle_counts.wall += 1,
                ParticleKind::Dummy => self.particle_counts.dummy += 1,
                ParticleKind::Fluid => self.particle_counts.fluid += 1,
            }
        }
        entities
    }

    /// Build the schedule now; an ambiguity or cycle is an error with the systems named.
    pub fn initialize(&mut self) -> Result<(), String> {
        self.schedule
            .initialize(&mut self.world)
            .map(|_| ())
            .map_err(|e| e.to_string(self.schedule.graph(), &self.world))
    }

    /// Advance one time step. Returns the fault that stopped it, if any.
    pub fn step(&mut self) -> Result<(), Fault> {
        self.schedule.run(&mut self.world);
        match &self.world.resource::<RunFault>().0 {
            Some(f) => Err(f.clone()),
            None => Ok(()),
        }
    }

    /// Step until `end_s`, calling `on_step` after each step (also after a step that faulted).
    pub fn run_until(
        &mut self,
        end_s: f64,
        mut on_step: impl FnMut(&mut Simulation),
    ) -> Result<(), Fault> {
        while self.time_s() < end_s - 1e-12 {
            let r = self.step();
            on_step(self);
            r?;
        }
        Ok(())
    }

    pub fn time_s(&self) -> f64 {
        self.world.resource::<SimClock>().time_s
    }
    pub fn steps(&self) -> u64 {
        self.world.resource::<SimClock>().step
    }
    pub fn end_time_s(&self) -> f64 {
        if self.dimension == 2 {
            self.world.resource::<SimParams<DVec2>>().end_time_s
        } else {
            self.world.resource::<SimParams<DVec3>>().end_time_s
        }
    }
    /// Set the end time (the time-step rule lands on it exactly).
    pub fn set_end_time_s(&mut self, end_s: f64) {
        if self.dimension == 2 {
            self.world.resource_mut::<SimParams<DVec2>>().end_time_s = end_s;
        } else {
            self.world.resource_mut::<SimParams<DVec3>>().end_time_s = end_s;
        }
    }
    /// Replace the case's fluid particles with the given state (before the first step): for
    /// frozen systems at a chosen flow state, refined states, or a state from elsewhere.
    /// Pressure starts at zero and density at rest; walls stay as the case built them.
    pub fn replace_fluid<V: Vector>(&mut self, positions_m: &[V], velocities_m_s: &[V]) {
        assert_eq!(
            positions_m.len(),
            velocities_m_s.len(),
            "one velocity per position"
        );
        let fluid: Vec<Entity> = self
            .world
            .query::<(Entity, &ParticleKind)>()
            .iter(&self.world)
            .filter(|(_, k)| k.is_fluid())
            .map(|(e, _)| e)
            .collect();
        for e in fluid {
            self.world.despawn(e);
        }
        let params = self.world.resource::<SimParams<V>>();
        let (volume, rho0) = (params.particle_volume_m, params.rest_density_kg_m3);
        self.world
            .spawn_batch(positions_m.iter().zip(velocities_m_s).map(move |(p, u)| {
                (
                    ParticleKind::Fluid,
                    Position(*p),
                    Velocity(*u),
                    Pressure(0.0),
                    Density(rho0),
                    Volume(volume),
                    FreeSurface(false),
                )
            }));
        self.particle_counts.fluid = positions_m.len();
    }

    pub fn arrays<V: Vector>(&self) -> &ParticleArrays<V> {
        self.world.resource::<ParticleArrays<V>>()
    }

    /// Bytes held per particle by the solver's data: packed arrays, neighbour list, cell
    /// index, PPE system and solver scratch.
    pub fn memory_bytes(&self) -> usize {
        let arrays = if self.dimension == 2 {
            self.world
                .resource::<ParticleArrays<DVec2>>()
                .memory_bytes()
        } else {
            self.world
                .resource::<ParticleArrays<DVec3>>()
                .memory_bytes()
        };
        arrays
            + self.world.resource::<NeighbourList>().memory_bytes()
            + self.world.resource::<GridIndex>().memory_bytes()
            + self.world.resource::<PpeSystem>().memory_bytes()
            + self
                .world
                .resource::<pressure_solve::PressureSolverRes>()
                .0
                .memory_bytes()
    }
}

pub mod prelude {
    pub use crate::solver::{
        CellLevelView, Preconditioner, PressureSolver, SolveError, SolveInfo, SolveParams,
    };
    pub use crate::summary::Summary;
    pub use crate::{ForceSlot, KinematicSlot, OutputSlot, ParticleCounts, SimSet, Simulation};
    pub use gpu::{Backend, ComputeBackend, CpuBackend};
}
