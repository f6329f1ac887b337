//! What a run writes besides `probes.csv` and `summary.json`: particle frames (Rerun recording,
//! VTK series), per-step time series, checkpoints, and the end-of-run pictures. The driver
//! calls [`Outputs::after_step`] after every step and [`Outputs::finish`] once at the end.
//!
//! A failed run keeps its last good outputs: after a fault nothing is written from the
//! faulted step (the frames and checkpoint of the last good state stay as they were), and the
//! pictures show the last good step.

pub mod checkpoint;
pub mod frame;
pub mod pictures;
pub mod recording;
pub mod vtk;

use anyhow::{Context, Result};
use checkpoint::{Checkpoint, OutputState, CHECKPOINT_FILE};
use frame::Frame;
use rayon::prelude::*;
use sim_core::prelude::*;
use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::time::Instant;
use systems::Simulation;

/// Which outputs a run writes, resolved from the case and the command line.
#[derive(Clone, Debug)]
pub struct OutputPlan {
    /// Rerun recording file; `None` writes none.
    pub rrd: Option<PathBuf>,
    pub vtk: bool,
    pub pictures: bool,
    pub color_by: ColorField,
    pub frame_interval_s: f64,
    /// Simulated time between checkpoints; `None` writes none.
    pub checkpoint_every_s: Option<f64>,
    pub probe_references: Vec<ProbeReference>,
    /// Unit of each probe's value, by probe name (chart axes).
    pub probe_units: Vec<(String, &'static str)>,
}

/// The output writers of one run.
pub struct Outputs {
    dir: PathBuf,
    plan: OutputPlan,
    case_ron: String,
    recorder: Option<recording::Recorder>,
    vtk: Option<vtk::VtkSeries>,
    pub state: OutputState,
    warned: HashSet<String>,
    /// Wall time spent writing outputs, s.
    pub output_wall_s: f64,
    /// Wall time of the run before this process (from a checkpoint), s.
    wall_before_s: f64,
    started: Instant,
}

impl Outputs {
    /// Open the writers. `resumed` is the output state of the checkpoint a resumed run starts
    /// from; a new run writes its initial frame here.
    pub fn start(
        dir: &Path,
        plan: OutputPlan,
        case_ron: &str,
        sim: &mut Simulation,
        resumed: Option<&OutputState>,
    ) -> Result<Outputs> {
        let state = match resumed {
            Some(s) => s.clone(),
            None => OutputState {
                recording_id: new_recording_id(),
                next_frame_s: 0.0,
                frames: Vec::new(),
                next_checkpoint_s: plan.checkpoint_every_s.unwrap_or(f64::INFINITY),
                checkpoint_every_s: plan.checkpoint_every_s.unwrap_or(f64::INFINITY),
                wall_time_s: 0.0,
            },
        };
        let recorder = match &plan.rrd {
            Some(path) => Some(recording::Recorder::create(
                path,
                &state.recording_id,
                sim.dimension,
                plan.color_by,
            )?),
            None => None,
        };
        let vtk = if plan.vtk {
            Some(vtk::VtkSeries::new(dir, state.frames.clone())?)
        } else {
            None
        };
        let mut outputs = Outputs {
            dir: dir.to_path_buf(),
            case_ron: case_ron.to_string(),
            recorder,
            vtk,
            wall_before_s: state.wall_time_s,
            state,
            plan,
            warned: HashSet::new(),
            output_wall_s: 0.0,
            started: Instant::now(),
        };
        if resumed.is_none() {
            outputs.write_frame(sim)?;
        }
        Ok(outputs)
    }

    fn warn(&mut self, message: String) {
        if self.warned.insert(message.clone()) {
            eprintln!("warning: {message}");
        }
    }

    /// Wall time of the whole run so far (across restarts), s.
    pub fn wall_time_s(&self) -> f64 {
        self.wall_before_s + self.started.elapsed().as_secs_f64()
    }

    fn write_frame(&mut self, sim: &mut Simulation) -> Result<()> {
        if self.recorder.is_some() || self.vtk.is_some() {
            let frame = self.capture(sim);
            if let Some(r) = &mut self.recorder {
                r.log_frame(&frame, sim)?;
            }
            if let Some(v) = &mut self.vtk {
                v.write(&frame)?;
            }
        }
        let (step, time_s) = (sim.steps(), sim.time_s());
        self.state.frames.retain(|(s, _)| *s != step);
        self.state.frames.push((step, time_s));
        let interval = self.plan.frame_interval_s;
        while self.state.next_frame_s <= time_s + 1e-12 {
            self.state.next_frame_s += interval;
        }
        Ok(())
    }

    /// After a good step: time series, and the frame and checkpoint when due.
    pub fn after_step(&mut self, sim: &mut Simulation) -> Result<()> {
        let start = Instant::now();
        if self.recorder.is_some() {
            let scalars = step_scalars(sim);
            let named: Vec<(&str, f64)> = scalars.iter().map(|(n, v)| (*n, *v)).collect();
            if let Some(r) = &mut self.recorder {
                r.log_step(sim, &named)?;
            }
        }
        let t = sim.time_s();
        if t + 1e-12 >= self.state.next_frame_s {
            self.write_frame(sim)?;
        }
        if let Some(every) = self.plan.checkpoint_every_s {
            if t + 1e-12 >= self.state.next_checkpoint_s {
                while self.state.next_checkpoint_s <= t + 1e-12 {
                    self.state.next_checkpoint_s += every;
                }
                self.write_checkpoint(sim)?;
            }
        }
        self.output_wall_s += start.elapsed().as_secs_f64();
        Ok(())
    }

    pub fn write_checkpoint(&mut self, sim: &mut Simulation) -> Result<()> {
        self.state.wall_time_s = self.wall_time_s();
        let c = Checkpoint::capture(sim, &self.case_ron, self.state.clone());
        c.write_atomic(&self.dir.join(CHECKPOINT_FILE))
    }

    /// End of the run. After a good run: the final frame (unless one was just written), the
    /// final checkpoint (when checkpointing), the pictures. After a fault: only the flush.
    pub fn finish(&mut self, sim: &mut Simulation, good: bool) -> Result<()> {
        if good {
            let step = sim.steps();
            if self.state.frames.last().map(|f| f.0) != Some(step) {
                self.write_frame(sim)?;
            }
            if self.plan.checkpoint_every_s.is_some() {
                self.write_checkpoint(sim)?;
            }
            if self.plan.pictures {
                let frame = self.capture(sim);
                self.write_pictures(sim, &frame, "")?;
            }
        } else if self.plan.pictures {
            // The pictures of the last good step, from the components (for the post-mortem).
            let frame = Frame::capture_last_good(sim);
            self.write_pictures(sim, &frame, " (last good step before the fault)")?;
        }
        if let Some(r) = &self.recorder {
            r.flush()?;
        }
        Ok(())
    }

    fn capture(&mut self, sim: &mut Simulation) -> Frame {
        let mut warnings = Vec::new();
        let frame = Frame::capture(sim, &mut |w| warnings.push(w));
        warnings.into_iter().for_each(|w| self.warn(w));
        frame
    }

    fn write_pictures(&mut self, sim: &mut Simulation, frame: &Frame, note: &str) -> Result<()> {
        let field = self.plan.color_by.name();
        let title = format!(
            "t = {:.4} s, step {}, coloured by {field}{note}",
            frame.time_s, frame.step
        );
        pictures::write_snapshot(frame, field, &title, &self.dir.join("snapshot.png"))?;
        let log = sim.world.resource::<ProbeLog>().clone();
        for (k, name) in log.names.iter().enumerate() {
            let samples: Vec<(f64, f64)> = log.rows.iter().map(|r| (r[0], r[k + 1])).collect();
            let reference = self
                .plan
                .probe_references
                .iter()
                .find(|r| r.probe == *name)
                .cloned();
            let points = match &reference {
                Some(r) => match pictures::read_reference(r) {
                    Ok(p) => Some((r.label.clone(), p)),
                    Err(e) => {
                        self.warn(format!(
                            "probe {name}: reference not drawn ({e}; output.probe_references)"
                        ));
                        None
                    }
                },
                None => None,
            };
            let unit = self
                .plan
                .probe_units
                .iter()
                .find(|(n, _)| n == name)
                .map_or("", |(_, u)| *u);
            pictures::write_probe_chart(
                name,
                unit,
                &samples,
                points.as_ref().map(|(l, p)| (l.as_str(), p.as_slice())),
                &self.dir.join(format!("probe_{name}.png")),
            )?;
        }
        Ok(())
    }
}

/// A recording id unique to this run (time and process), kept across restarts.
fn new_recording_id() -> String {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos());
    format!("isph-{nanos:x}-{}", std::process::id())
}

/// Per-step scalars of the recording.
pub fn step_scalars(sim: &Simulation) -> Vec<(&'static str, f64)> {
    let w = &sim.world;
    let clock = w.resource::<SimClock>();
    let stats = w.resource::<SolverStats>();
    let diag = w.resource::<StepDiagnostics>();
    let div = if sim.dimension == 2 {
        max_velocity_divergence::<DVec2>(sim)
    } else {
        max_velocity_divergence::<DVec3>(sim)
    };
    vec![
        ("dt_s", clock.dt_s),
        ("solver_iterations", stats.last_iterations as f64),
        ("solver_relative_residual", stats.last_relative_residual),
        ("kinetic_energy_j", diag.kinetic_energy_j),
        ("max_speed_m_s", diag.max_speed_m_s),
        ("max_velocity_divergence_1_s", div),
        ("free_surface_particles", diag.free_surface_particles as f64),
    ]
}

/// max_i |div u_i| over the fluid, div u_i = sum_j V_j (u_j - u_i) . grad_i W_ij (the
/// divergence the PPE drives to zero), on the step's neighbour list and end-of-step velocities.
/// Where the list's index is on the host, the host sums in f64; where it stayed on the
/// device (the GPU backend's default stages), the device sums (kernel `velocity_divergence`,
/// f32 from split positions and velocities), so a run that records this every step does
/// not bring the list to the host for it.
pub fn max_velocity_divergence<V: Vector>(sim: &Simulation) -> f64 {
    let w = &sim.world;
    let a = w.resource::<ParticleArrays<V>>();
    let list = w.resource::<NeighbourList>();
    let params = w.resource::<SimParams<V>>();
    let kernel = params.kernel;
    if list.start.len() != a.len() + 1 {
        return 0.0;
    }
    if !list.index_on_host() {
        let origin_m = w.resource::<GridIndex>().grid.origin_m;
        let query = gpu::DivergenceQuery {
            particles: systems::device_stages::pair_particles(a, list, params, origin_m),
        };
        match w.resource::<gpu::Backend>().velocity_divergence(&query) {
            Some(Ok(div)) => {
                return (0..a.len())
                    .into_par_iter()
                    .filter(|&i| a.kind[i].is_fluid())
                    .map(|i| div[i].abs())
                    .reduce(|| 0.0, f64::max);
            }
            Some(Err(e)) => {
                eprintln!(
                    "note: the velocity divergence on the device failed ({e}); the host sums it"
                )
            }
            None => {}
        }
    }
    (0..a.len())
        .into_par_iter()
        .filter(|&i| a.kind[i].is_fluid())
        .map(|i| {
            let mut div = 0.0;
            for &j in list.of(i) {
                let j = j as usize;
                let r = params.separation(a.position[i], a.position[j]);
                let grad = r * kernel.dw_dr_over_r(r.norm());
                div += a.volume[j] * (a.velocity[j] - a.velocity[i]).dot(grad);
            }
            div.abs()
        })
        .reduce(|| 0.0, f64::max)
}

/// Rewrite `probes.csv` from `rows` (on resume, so the file holds exactly the checkpoint's
/// samples before the run goes on appending), atomically.
pub fn rewrite_probes_csv(path: &Path, names: &[String], rows: &[Vec<f64>]) -> Result<()> {
    let mut text = format!("t,{}\n", names.join(","));
    for row in rows {
        let line: Vec<String> = row.iter().map(|v| format!("{v:.9e}")).collect();
        text.push_str(&line.join(","));
        text.push('\n');
    }
    let tmp = path.with_extension("csv.tmp");
    std::fs::write(&tmp, text).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display()))
}
