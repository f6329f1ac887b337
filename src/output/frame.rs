//! One output frame: every particle's position and fields at the end of a step, in a form the
//! writers (Rerun, VTK, PNG) share. Coordinates are always 3 entries (z = 0 in 2D).

use sim_core::prelude::*;
use systems::Simulation;

/// Particle kind as a number in the outputs.
pub fn kind_code(kind: ParticleKind) -> f64 {
    match kind {
        ParticleKind::Fluid => 0.0,
        ParticleKind::Wall => 1.0,
        ParticleKind::Dummy => 2.0,
    }
}

#[derive(Clone, Debug, Default)]
pub struct Frame {
    pub step: u64,
    pub time_s: f64,
    pub dimension: usize,
    pub spacing_m: f64,
    pub kind: Vec<ParticleKind>,
    pub position_m: Vec<[f64; 3]>,
    pub velocity_m_s: Vec<[f64; 3]>,
    /// Per-particle scalar fields: the built-in ones ([`ColorField::name`], density) first,
    /// then the fields systems set in [`ParticleFields`].
    pub fields: Vec<(String, Vec<f64>)>,
}

impl Frame {
    pub fn field(&self, name: &str) -> Option<&[f64]> {
        self.fields
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, v)| v.as_slice())
    }

    pub fn len(&self) -> usize {
        self.position_m.len()
    }

    pub fn is_empty(&self) -> bool {
        self.position_m.is_empty()
    }

    /// The state of `sim` after its last step (or the initial state before the first).
    /// Warnings (a user field of the wrong length) go to `warn`.
    pub fn capture(sim: &mut Simulation, warn: &mut dyn FnMut(String)) -> Frame {
        if sim.dimension == 2 {
            capture::<DVec2>(sim, warn, false)
        } else {
            capture::<DVec3>(sim, warn, false)
        }
    }

    /// The state of the last good step after a fault: read from the components (the packed
    /// arrays hold the faulted step); no neighbour counts or fields of one's own.
    pub fn capture_last_good(sim: &mut Simulation) -> Frame {
        let mut ignore = |_| {};
        if sim.dimension == 2 {
            capture::<DVec2>(sim, &mut ignore, true)
        } else {
            capture::<DVec3>(sim, &mut ignore, true)
        }
    }
}

fn xyz<V: Vector>(v: V) -> [f64; 3] {
    let mut out = [0.0; 3];
    for (k, o) in out.iter_mut().enumerate().take(V::DIM) {
        *o = v.axis(k);
    }
    out
}

fn capture<V: Vector>(
    sim: &mut Simulation,
    warn: &mut dyn FnMut(String),
    from_components: bool,
) -> Frame {
    let total = sim.particle_counts.total();
    let clock = sim.world.resource::<SimClock>().clone();
    let spacing_m = sim.world.resource::<SimParams<V>>().spacing_m;
    let mut frame = Frame {
        step: clock.step,
        time_s: clock.time_s,
        dimension: V::DIM,
        spacing_m,
        ..Default::default()
    };
    let arrays = sim.world.resource::<ParticleArrays<V>>();
    let (pressure, density, free_surface, neighbours);
    if arrays.len() == total && total > 0 && !from_components {
        // After a step: the packed arrays hold every particle, and user fields index them.
        frame.kind = arrays.kind.clone();
        frame.position_m = arrays.position.iter().map(|&x| xyz(x)).collect();
        frame.velocity_m_s = arrays.velocity.iter().map(|&u| xyz(u)).collect();
        pressure = arrays.pressure.clone();
        density = arrays.density.clone();
        free_surface = arrays
            .free_surface
            .iter()
            .map(|&f| f as u8 as f64)
            .collect::<Vec<_>>();
        let list = sim.world.resource::<NeighbourList>();
        neighbours = (0..total)
            .map(|i| {
                if i + 1 < list.start.len() {
                    (list.start[i + 1] - list.start[i]) as f64
                } else {
                    0.0
                }
            })
            .collect::<Vec<_>>();
    } else {
        // Before the first step: read the components.
        let mut q = sim.world.query::<(
            &ParticleKind,
            &Position<V>,
            Option<&Velocity<V>>,
            Option<&Pressure>,
            Option<&Density>,
            Option<&FreeSurface>,
        )>();
        let (mut p, mut rho, mut fs) = (Vec::new(), Vec::new(), Vec::new());
        for (k, x, u, pr, d, f) in q.iter(&sim.world) {
            frame.kind.push(*k);
            frame.position_m.push(xyz(x.0));
            frame.velocity_m_s.push(u.map_or([0.0; 3], |u| xyz(u.0)));
            p.push(pr.map_or(0.0, |v| v.0));
            rho.push(d.map_or(0.0, |v| v.0));
            fs.push(f.map_or(0.0, |v| v.0 as u8 as f64));
        }
        neighbours = vec![0.0; frame.kind.len()];
        (pressure, density, free_surface) = (p, rho, fs);
    }
    let speed: Vec<f64> = frame
        .velocity_m_s
        .iter()
        .map(|u| (u[0] * u[0] + u[1] * u[1] + u[2] * u[2]).sqrt())
        .collect();
    let kind: Vec<f64> = frame.kind.iter().map(|&k| kind_code(k)).collect();
    for field in ColorField::ALL {
        let values = match field {
            ColorField::Pressure => pressure.clone(),
            ColorField::Speed => speed.clone(),
            ColorField::Kind => kind.clone(),
            ColorField::FreeSurface => free_surface.clone(),
            ColorField::Neighbours => neighbours.clone(),
        };
        frame.fields.push((field.name().to_string(), values));
    }
    frame.fields.push(("density_kg_m3".to_string(), density));
    let n = frame.len();
    if from_components {
        return frame;
    }
    for (name, values) in &sim.world.resource::<ParticleFields>().fields {
        if values.len() == n {
            frame.fields.push((name.clone(), values.clone()));
        } else {
            warn(format!(
                "field {name:?} has {} values for {n} particles at step {}; not written",
                values.len(),
                frame.step
            ));
        }
    }
    frame
}
