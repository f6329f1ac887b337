//! Checkpoint and restart: the whole state a run carries from one step to the next, in one
//! versioned, checksummed binary file, written atomically.
//!
//! What a step reads from the previous one is the particle components (position, velocity,
//! pressure, density, free-surface flag of every fluid particle: the pressure warm-starts the
//! solve), the clock, the probe log and the running statistics. Everything else (the packed
//! arrays, neighbour list, PPE system, multigrid hierarchy) is rebuilt by the next step from
//! those. Walls come from the case. So a run restored from a checkpoint computes the same
//! steps bit for bit as the run that wrote it (`tests/checkpoint_restart.rs`).
//!
//! File layout (little-endian): the magic `ISPHCKPT`, the format version (u32), the payload
//! length (u64), an FNV-1a 64-bit checksum of the payload (u64), then the payload. A file with
//! another magic, another version, a short payload or a wrong checksum is refused with a
//! message that says which.
//!
//! Resources that a user's own systems add to the world are not in the checkpoint.

use anyhow::{bail, Context, Result};
use bevy_ecs::prelude::{Entity, World};
use sim_core::prelude::*;
use std::io::Write;
use std::path::{Path, PathBuf};
use systems::Simulation;

pub const CHECKPOINT_FILE: &str = "checkpoint.isph";
pub const CHECKPOINT_MAGIC: &[u8; 8] = b"ISPHCKPT";
/// The checkpoint format this build writes and reads.
pub const CHECKPOINT_VERSION: u32 = 1;
const HEADER_BYTES: usize = 8 + 4 + 8 + 8;

/// Fault injection for the crash test: `ISPH_FAULT_ABORT_IN_CHECKPOINT=N` aborts the process
/// (as a kill would) after writing half of the N-th checkpoint's temporary file.
pub const FAULT_ENV: &str = "ISPH_FAULT_ABORT_IN_CHECKPOINT";

/// The fluid particles' state, sorted by entity.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct FluidState {
    pub entity_bits: Vec<u64>,
    /// `dimension` coordinates per particle.
    pub position_m: Vec<f64>,
    pub velocity_m_s: Vec<f64>,
    pub pressure_pa: Vec<f64>,
    pub density_kg_m3: Vec<f64>,
    pub free_surface: Vec<bool>,
}

/// Where the run's outputs stood (so a resumed run continues its frame series).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct OutputState {
    /// Rerun recording id: a resumed run writes a new file with the same id, which the viewer
    /// merges with the first into one timeline.
    pub recording_id: String,
    pub next_frame_s: f64,
    /// (step, simulated time in s) of every frame written so far.
    pub frames: Vec<(u64, f64)>,
    pub next_checkpoint_s: f64,
    /// Simulated time between checkpoints, s (infinite: none).
    pub checkpoint_every_s: f64,
    /// Wall time of the run so far, s.
    pub wall_time_s: f64,
}

#[derive(Clone, Debug, Default, PartialEq)]
pub struct Checkpoint {
    /// The resolved case (RON) the run was built from.
    pub case_ron: String,
    pub dimension: u32,
    pub step: u64,
    pub time_s: f64,
    pub dt_s: f64,
    pub dt_limit: String,
    pub fluid: FluidState,
    pub probe_rows: Vec<Vec<f64>>,
    pub probe_next_sample_s: f64,
    pub solver_solves: u64,
    pub solver_iterations_total: u64,
    pub solver_iterations_max: u64,
    pub solver_last_iterations: u64,
    pub solver_last_relative_residual: f64,
    pub solver_failures: u64,
    pub preconditioner_fallbacks: u64,
    pub preconditioner_setup_s: f64,
    pub wall_guard_events: u64,
    pub stage_seconds: [f64; 7],
    pub ecs_sync_s: f64,
    pub outputs: OutputState,
}

impl Checkpoint {
    /// The state of `sim` between steps.
    pub fn capture(sim: &mut Simulation, case_ron: &str, outputs: OutputState) -> Checkpoint {
        let fluid = if sim.dimension == 2 {
            fluid_state::<DVec2>(&mut sim.world)
        } else {
            fluid_state::<DVec3>(&mut sim.world)
        };
        let w = &sim.world;
        let clock = w.resource::<SimClock>();
        let log = w.resource::<ProbeLog>();
        let stats = w.resource::<SolverStats>();
        let timers = w.resource::<StageTimers>();
        Checkpoint {
            case_ron: case_ron.to_string(),
            dimension: sim.dimension as u32,
            step: clock.step,
            time_s: clock.time_s,
            dt_s: clock.dt_s,
            dt_limit: clock.dt_limit.to_string(),
            fluid,
            probe_rows: log.rows.clone(),
            probe_next_sample_s: log.next_sample_s,
            solver_solves: stats.solves,
            solver_iterations_total: stats.iterations_total,
            solver_iterations_max: stats.iterations_max,
            solver_last_iterations: stats.last_iterations,
            solver_last_relative_residual: stats.last_relative_residual,
            solver_failures: stats.failures,
            preconditioner_fallbacks: stats.preconditioner_fallbacks,
            preconditioner_setup_s: stats.preconditioner_setup_s,
            wall_guard_events: w.resource::<WallGuard>().events,
            stage_seconds: timers.seconds,
            ecs_sync_s: timers.ecs_sync_s,
            outputs,
        }
    }

    /// Put this state into a simulation freshly built from the checkpoint's case.
    pub fn restore(&self, sim: &mut Simulation) -> Result<()> {
        if sim.dimension as u32 != self.dimension {
            bail!(
                "checkpoint is {}D but the case builds a {}D simulation",
                self.dimension,
                sim.dimension
            );
        }
        if sim.dimension == 2 {
            restore_fluid::<DVec2>(&mut sim.world, &self.fluid)?;
        } else {
            restore_fluid::<DVec3>(&mut sim.world, &self.fluid)?;
        }
        let w = &mut sim.world;
        let mut clock = w.resource_mut::<SimClock>();
        clock.step = self.step;
        clock.time_s = self.time_s;
        clock.dt_s = self.dt_s;
        clock.dt_limit = match self.dt_limit.as_str() {
            "cfl" => "cfl",
            "viscous" => "viscous",
            "force" => "force",
            "max" => "max",
            _ => "",
        };
        let mut log = w.resource_mut::<ProbeLog>();
        if self
            .probe_rows
            .iter()
            .any(|r| r.len() != log.names.len() + 1)
        {
            bail!(
                "the checkpoint does not match its case: its probe rows do not have t and {} probes",
                log.names.len()
            );
        }
        log.rows = self.probe_rows.clone();
        log.next_sample_s = self.probe_next_sample_s;
        let mut stats = w.resource_mut::<SolverStats>();
        stats.solves = self.solver_solves;
        stats.iterations_total = self.solver_iterations_total;
        stats.iterations_max = self.solver_iterations_max;
        stats.last_iterations = self.solver_last_iterations;
        stats.last_relative_residual = self.solver_last_relative_residual;
        stats.failures = self.solver_failures;
        stats.preconditioner_fallbacks = self.preconditioner_fallbacks;
        stats.preconditioner_setup_s = self.preconditioner_setup_s;
        w.resource_mut::<WallGuard>().events = self.wall_guard_events;
        let mut timers = w.resource_mut::<StageTimers>();
        timers.seconds = self.stage_seconds;
        timers.ecs_sync_s = self.ecs_sync_s;
        Ok(())
    }

    /// The file's bytes: header and payload.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut p = Encoder::default();
        p.str(&self.case_ron);
        p.u64(self.dimension as u64);
        p.u64(self.step);
        p.f64(self.time_s);
        p.f64(self.dt_s);
        p.str(&self.dt_limit);
        let f = &self.fluid;
        p.u64(f.entity_bits.len() as u64);
        f.entity_bits.iter().for_each(|&b| p.u64(b));
        p.f64s(&f.position_m);
        p.f64s(&f.velocity_m_s);
        p.f64s(&f.pressure_pa);
        p.f64s(&f.density_kg_m3);
        p.u64(f.free_surface.len() as u64);
        p.bytes.extend(f.free_surface.iter().map(|&b| b as u8));
        p.u64(self.probe_rows.len() as u64);
        self.probe_rows.iter().for_each(|r| p.f64s(r));
        p.f64(self.probe_next_sample_s);
        for v in [
            self.solver_solves,
            self.solver_iterations_total,
            self.solver_iterations_max,
            self.solver_last_iterations,
            self.solver_failures,
            self.preconditioner_fallbacks,
            self.wall_guard_events,
        ] {
            p.u64(v);
        }
        p.f64(self.solver_last_relative_residual);
        p.f64(self.preconditioner_setup_s);
        p.f64s(&self.stage_seconds);
        p.f64(self.ecs_sync_s);
        let o = &self.outputs;
        p.str(&o.recording_id);
        p.f64(o.next_frame_s);
        p.u64(o.frames.len() as u64);
        for &(step, t) in &o.frames {
            p.u64(step);
            p.f64(t);
        }
        p.f64(o.next_checkpoint_s);
        p.f64(o.checkpoint_every_s);
        p.f64(o.wall_time_s);

        let mut out = Vec::with_capacity(HEADER_BYTES + p.bytes.len());
        out.extend_from_slice(CHECKPOINT_MAGIC);
        out.extend_from_slice(&CHECKPOINT_VERSION.to_le_bytes());
        out.extend_from_slice(&(p.bytes.len() as u64).to_le_bytes());
        out.extend_from_slice(&fnv1a(&p.bytes).to_le_bytes());
        out.extend_from_slice(&p.bytes);
        out
    }

    /// Parse a checkpoint file's bytes; every defect is an error that says what is wrong.
    pub fn from_bytes(bytes: &[u8]) -> Result<Checkpoint, String> {
        if bytes.len() < 8 || &bytes[..8] != CHECKPOINT_MAGIC {
            return Err("not an isph checkpoint (the file does not start with ISPHCKPT)".into());
        }
        if bytes.len() < HEADER_BYTES {
            return Err(format!(
                "truncated: {} bytes, shorter than the {HEADER_BYTES}-byte header",
                bytes.len()
            ));
        }
        let version = u32::from_le_bytes(bytes[8..12].try_into().unwrap());
        if version != CHECKPOINT_VERSION {
            return Err(format!(
                "checkpoint format version {version}; this build reads version {CHECKPOINT_VERSION}"
            ));
        }
        let len = u64::from_le_bytes(bytes[12..20].try_into().unwrap()) as usize;
        let checksum = u64::from_le_bytes(bytes[20..28].try_into().unwrap());
        let payload = &bytes[HEADER_BYTES..];
        if payload.len() < len {
            return Err(format!(
                "truncated: the header announces {len} bytes of state, the file holds {}",
                payload.len()
            ));
        }
        if payload.len() > len {
            return Err(format!(
                "{} bytes after the end of the state (the file is not one checkpoint)",
                payload.len() - len
            ));
        }
        if fnv1a(payload) != checksum {
            return Err("corrupt: the checksum of the state does not match".into());
        }
        let mut d = Decoder {
            bytes: payload,
            at: 0,
        };
        let mut c = Checkpoint {
            case_ron: d.str()?,
            dimension: d.u64()? as u32,
            step: d.u64()?,
            time_s: d.f64()?,
            dt_s: d.f64()?,
            dt_limit: d.str()?,
            ..Default::default()
        };
        let n = d.u64()? as usize;
        d.check_room(n, 8)?;
        c.fluid.entity_bits = (0..n).map(|_| d.u64()).collect::<Result<_, _>>()?;
        c.fluid.position_m = d.f64s()?;
        c.fluid.velocity_m_s = d.f64s()?;
        c.fluid.pressure_pa = d.f64s()?;
        c.fluid.density_kg_m3 = d.f64s()?;
        let m = d.u64()? as usize;
        c.fluid.free_surface = d.take(m)?.iter().map(|&b| b != 0).collect();
        let dim = c.dimension as usize;
        let f = &c.fluid;
        if f.position_m.len() != n * dim
            || f.velocity_m_s.len() != n * dim
            || f.pressure_pa.len() != n
            || f.density_kg_m3.len() != n
            || f.free_surface.len() != n
        {
            return Err("inconsistent: the particle arrays have different lengths".into());
        }
        let rows = d.u64()? as usize;
        d.check_room(rows, 8)?;
        c.probe_rows = (0..rows).map(|_| d.f64s()).collect::<Result<_, _>>()?;
        c.probe_next_sample_s = d.f64()?;
        c.solver_solves = d.u64()?;
        c.solver_iterations_total = d.u64()?;
        c.solver_iterations_max = d.u64()?;
        c.solver_last_iterations = d.u64()?;
        c.solver_failures = d.u64()?;
        c.preconditioner_fallbacks = d.u64()?;
        c.wall_guard_events = d.u64()?;
        c.solver_last_relative_residual = d.f64()?;
        c.preconditioner_setup_s = d.f64()?;
        let stages = d.f64s()?;
        c.stage_seconds = stages
            .try_into()
            .map_err(|_| "inconsistent: expected 7 stage timers".to_string())?;
        c.ecs_sync_s = d.f64()?;
        c.outputs.recording_id = d.str()?;
        c.outputs.next_frame_s = d.f64()?;
        let frames = d.u64()? as usize;
        d.check_room(frames, 16)?;
        for _ in 0..frames {
            let step = d.u64()?;
            c.outputs.frames.push((step, d.f64()?));
        }
        c.outputs.next_checkpoint_s = d.f64()?;
        c.outputs.checkpoint_every_s = d.f64()?;
        c.outputs.wall_time_s = d.f64()?;
        if d.at != payload.len() {
            return Err("inconsistent: unread bytes at the end of the state".into());
        }
        Ok(c)
    }

    /// Read `path`; the error names the file.
    pub fn read(path: &Path) -> Result<Checkpoint> {
        let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
        Checkpoint::from_bytes(&bytes).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))
    }

    /// Write atomically: a temporary file beside `path`, synced, then renamed over it, so a
    /// run killed at any moment leaves the last complete checkpoint in place.
    pub fn write_atomic(&self, path: &Path) -> Result<()> {
        let bytes = self.to_bytes();
        let tmp = temporary_path(path);
        let mut file =
            std::fs::File::create(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
        if fault_abort_now() {
            let _ = file.write_all(&bytes[..bytes.len() / 2]);
            let _ = file.sync_all();
            std::process::abort();
        }
        file.write_all(&bytes)
            .and_then(|_| file.sync_all())
            .with_context(|| format!("writing {}", tmp.display()))?;
        drop(file);
        std::fs::rename(&tmp, path)
            .with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))?;
        if let Some(dir) = path.parent() {
            // The rename is durable once the folder is synced (best effort: not every
            // filesystem allows opening a folder).
            if let Ok(d) = std::fs::File::open(dir) {
                let _ = d.sync_all();
            }
        }
        Ok(())
    }
}

pub fn temporary_path(path: &Path) -> PathBuf {
    let mut name = path.file_name().unwrap_or_default().to_os_string();
    name.push(".tmp");
    path.with_file_name(name)
}

fn fault_abort_now() -> bool {
    use std::sync::atomic::{AtomicU64, Ordering};
    static WRITES: AtomicU64 = AtomicU64::new(0);
    let n = WRITES.fetch_add(1, Ordering::SeqCst) + 1;
    std::env::var(FAULT_ENV)
        .ok()
        .and_then(|v| v.parse::<u64>().ok())
        == Some(n)
}

fn fluid_state<V: Vector>(world: &mut World) -> FluidState {
    let mut q = world.query::<(
        Entity,
        &ParticleKind,
        &Position<V>,
        &Velocity<V>,
        &Pressure,
        &Density,
        &FreeSurface,
    )>();
    let mut rows: Vec<_> = q
        .iter(world)
        .filter(|r| r.1.is_fluid())
        .map(|(e, _, x, u, p, rho, fs)| (e.to_bits(), x.0, u.0, p.0, rho.0, fs.0))
        .collect();
    rows.sort_unstable_by_key(|r| r.0);
    let mut s = FluidState::default();
    for (bits, x, u, p, rho, fs) in rows {
        s.entity_bits.push(bits);
        s.position_m.extend(x.to_vec());
        s.velocity_m_s.extend(u.to_vec());
        s.pressure_pa.push(p);
        s.density_kg_m3.push(rho);
        s.free_surface.push(fs);
    }
    s
}

fn restore_fluid<V: Vector>(world: &mut World, state: &FluidState) -> Result<()> {
    let d = V::DIM;
    let index: std::collections::HashMap<u64, usize> = state
        .entity_bits
        .iter()
        .enumerate()
        .map(|(i, &b)| (b, i))
        .collect();
    let mut q = world.query::<(
        Entity,
        &ParticleKind,
        &mut Position<V>,
        &mut Velocity<V>,
        &mut Pressure,
        &mut Density,
        &mut FreeSurface,
    )>();
    let mut restored = 0usize;
    for (e, kind, mut x, mut u, mut p, mut rho, mut fs) in q.iter_mut(world) {
        if !kind.is_fluid() {
            continue;
        }
        let Some(&i) = index.get(&e.to_bits()) else {
            bail!(
                "the checkpoint does not match its case: fluid particle {e:?} has no saved state"
            );
        };
        x.0 = V::from_slice(&state.position_m[i * d..(i + 1) * d]);
        u.0 = V::from_slice(&state.velocity_m_s[i * d..(i + 1) * d]);
        p.0 = state.pressure_pa[i];
        rho.0 = state.density_kg_m3[i];
        fs.0 = state.free_surface[i];
        restored += 1;
    }
    if restored != state.entity_bits.len() {
        bail!(
            "the checkpoint does not match its case: {} saved fluid particles, the case builds {restored}",
            state.entity_bits.len()
        );
    }
    Ok(())
}

/// 64-bit FNV-1a: catches truncation and bit rot (not an adversary).
fn fnv1a(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

#[derive(Default)]
struct Encoder {
    bytes: Vec<u8>,
}

impl Encoder {
    fn u64(&mut self, v: u64) {
        self.bytes.extend_from_slice(&v.to_le_bytes());
    }
    /// Bit patterns, so every value (NaN payloads included) comes back identical.
    fn f64(&mut self, v: f64) {
        self.u64(v.to_bits());
    }
    fn f64s(&mut self, v: &[f64]) {
        self.u64(v.len() as u64);
        v.iter().for_each(|&x| self.f64(x));
    }
    fn str(&mut self, s: &str) {
        self.u64(s.len() as u64);
        self.bytes.extend_from_slice(s.as_bytes());
    }
}

struct Decoder<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl Decoder<'_> {
    fn take(&mut self, n: usize) -> Result<&[u8], String> {
        if self.bytes.len() - self.at < n {
            return Err(format!(
                "inconsistent: a field at byte {} runs past the end of the state",
                self.at
            ));
        }
        let s = &self.bytes[self.at..self.at + n];
        self.at += n;
        Ok(s)
    }
    /// A count read from the file must fit in what is left (no huge allocation from a bad count).
    fn check_room(&self, count: usize, bytes_each: usize) -> Result<(), String> {
        if count.saturating_mul(bytes_each) > self.bytes.len() - self.at {
            return Err(format!(
                "inconsistent: a count of {count} at byte {} exceeds the state",
                self.at
            ));
        }
        Ok(())
    }
    fn u64(&mut self) -> Result<u64, String> {
        Ok(u64::from_le_bytes(self.take(8)?.try_into().unwrap()))
    }
    fn f64(&mut self) -> Result<f64, String> {
        Ok(f64::from_bits(self.u64()?))
    }
    fn f64s(&mut self) -> Result<Vec<f64>, String> {
        let n = self.u64()? as usize;
        self.check_room(n, 8)?;
        (0..n).map(|_| self.f64()).collect()
    }
    fn str(&mut self) -> Result<String, String> {
        let n = self.u64()? as usize;
        self.check_room(n, 1)?;
        String::from_utf8(self.take(n)?.to_vec())
            .map_err(|_| "inconsistent: a text field is not UTF-8".to_string())
    }
}
