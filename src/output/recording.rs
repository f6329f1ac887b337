//! Headless Rerun recording (`recording.rrd`), opened later with the Rerun viewer
//! (`rerun out/dam_break_2d/recording.rrd`). The entity paths are listed in
//! `docs/rerun_entities.md`; in short:
//!
//! - `particles/fluid`: points (radius half the spacing) coloured by the case's `color_by`
//!   field, with every field's values attached (`Fields:<name>`, shown on hover and in the
//!   dataframe view) and every field's colouring attached (`<Name>Colors:colors`), which a
//!   view switches to through the viewer's component mapping of the points' `colors`.
//! - `particles/boundary`: wall and dummy particles, logged once (they do not move).
//! - `cells/occupancy`: the non-empty background cells, coloured by particle count.
//! - `cells/level_<k>`: the cells of multigrid level k, coloured by class (fluid, free surface,
//!   wall, empty).
//! - `scalars/<name>` and `probes/<name>`: per-step time series; `timing/<stage>_s` the wall
//!   time of each stage in the step.
//!
//! Two timelines: `step` (sequence) and `sim_time` (simulated time as a duration in s).

use super::frame::Frame;
use anyhow::{Context, Result};
use rerun::external::arrow;
use rerun::{RecordingStream, RecordingStreamBuilder};
use sim_core::prelude::*;
use std::path::Path;
use std::sync::Arc;
use systems::solver::mgcg::CellClass as CellClassMg;
use systems::solver::CellLevelView;
use systems::Simulation;

pub const APPLICATION_ID: &str = "isph";

/// Colour of a value in [0, 1]: a perceptually ordered blue-green-yellow map (viridis
/// anchors, linearly interpolated).
pub fn colormap(t: f64) -> [u8; 3] {
    const ANCHORS: [[f64; 3]; 5] = [
        [68.0, 1.0, 84.0],
        [59.0, 82.0, 139.0],
        [33.0, 145.0, 140.0],
        [94.0, 201.0, 98.0],
        [253.0, 231.0, 37.0],
    ];
    let t = if t.is_finite() {
        t.clamp(0.0, 1.0)
    } else {
        0.0
    };
    let x = t * (ANCHORS.len() - 1) as f64;
    let i = (x.floor() as usize).min(ANCHORS.len() - 2);
    let f = x - i as f64;
    let mut c = [0u8; 3];
    for k in 0..3 {
        c[k] = (ANCHORS[i][k] + f * (ANCHORS[i + 1][k] - ANCHORS[i][k])).round() as u8;
    }
    c
}

/// Colours of `values` (categorical for kind and the free-surface flag, the colour map over
/// the values' own range otherwise); returns the colours and the range used.
pub fn colours_for(field: &str, values: &[f64]) -> (Vec<[u8; 3]>, (f64, f64)) {
    match field {
        "kind" => (
            values
                .iter()
                .map(|&k| match k as i64 {
                    0 => [40, 110, 220],
                    1 => [120, 120, 120],
                    _ => [190, 190, 190],
                })
                .collect(),
            (0.0, 2.0),
        ),
        "free_surface" => (
            values
                .iter()
                .map(|&f| {
                    if f > 0.5 {
                        [230, 80, 40]
                    } else {
                        [40, 110, 220]
                    }
                })
                .collect(),
            (0.0, 1.0),
        ),
        _ => {
            let (lo, hi) = robust_range(values);
            let span = if hi > lo { hi - lo } else { 1.0 };
            (
                values.iter().map(|&v| colormap((v - lo) / span)).collect(),
                (lo, hi),
            )
        }
    }
}

/// The 1st to 99th percentile of the finite values (the whole range below 100 values), so
/// that a few splash particles do not wash out the colours of the rest.
pub fn robust_range(values: &[f64]) -> (f64, f64) {
    let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return (0.0, 0.0);
    }
    v.sort_unstable_by(f64::total_cmp);
    if v.len() < 100 {
        return (v[0], v[v.len() - 1]);
    }
    let at = |q: f64| v[((v.len() - 1) as f64 * q).round() as usize];
    (at(0.01), at(0.99))
}

fn rgb(c: [u8; 3]) -> rerun::Color {
    rerun::Color::from_rgb(c[0], c[1], c[2])
}

/// Archetype name of a field's colouring: `pressure_pa` -> `PressurePaColors`.
pub fn colouring_archetype(field: &str) -> String {
    let mut s: String = field
        .split('_')
        .map(|w| {
            let mut c = w.chars();
            c.next()
                .map(|f| f.to_uppercase().collect::<String>() + c.as_str())
                .unwrap_or_default()
        })
        .collect();
    s.push_str("Colors");
    s
}

fn class_colour(class: CellClassMg) -> [u8; 3] {
    match class {
        CellClassMg::Fluid => [40, 110, 220],
        CellClassMg::FreeSurface => [80, 200, 230],
        CellClassMg::Wall => [110, 110, 110],
        CellClassMg::Empty => [230, 230, 230],
    }
}

pub struct Recorder {
    rec: RecordingStream,
    dimension: usize,
    color_by: ColorField,
    boundary_logged: bool,
    last_stage_s: [f64; 7],
}

impl Recorder {
    /// Start a recording file; `recording_id` is kept across a checkpoint restart so the
    /// viewer merges the files of one run.
    pub fn create(
        path: &Path,
        recording_id: &str,
        dimension: usize,
        color_by: ColorField,
    ) -> Result<Self> {
        let rec = RecordingStreamBuilder::new(APPLICATION_ID)
            .recording_id(recording_id)
            .save(path)
            .with_context(|| format!("creating the Rerun recording {}", path.display()))?;
        Ok(Self {
            rec,
            dimension,
            color_by,
            boundary_logged: false,
            last_stage_s: [0.0; 7],
        })
    }

    fn set_time(&self, step: u64, time_s: f64) {
        self.rec.set_time_sequence("step", step as i64);
        self.rec.set_duration_secs("sim_time", time_s);
    }

    fn points(&self, positions: &[[f64; 3]], radius: f32) -> PointsBatch {
        if self.dimension == 2 {
            PointsBatch::D2(
                rerun::Points2D::new(positions.iter().map(|p| [p[0] as f32, p[1] as f32]))
                    .with_radii([radius]),
            )
        } else {
            PointsBatch::D3(
                rerun::Points3D::new(
                    positions
                        .iter()
                        .map(|p| [p[0] as f32, p[1] as f32, p[2] as f32]),
                )
                .with_radii([radius]),
            )
        }
    }

    fn log_points(&self, path: &str, batch: PointsBatch, colours: Vec<[u8; 3]>) -> Result<()> {
        let colours = colours.into_iter().map(rgb);
        match batch {
            PointsBatch::D2(p) => self.rec.log(path, &p.with_colors(colours))?,
            PointsBatch::D3(p) => self.rec.log(path, &p.with_colors(colours))?,
        }
        Ok(())
    }

    /// The particles and the cells of one frame.
    pub fn log_frame(&mut self, frame: &Frame, sim: &Simulation) -> Result<()> {
        self.set_time(frame.step, frame.time_s);
        let radius = (0.5 * frame.spacing_m) as f32;
        let fluid: Vec<usize> = (0..frame.len())
            .filter(|&i| frame.kind[i].is_fluid())
            .collect();
        let pick = |values: &[f64], idx: &[usize]| -> Vec<f64> {
            idx.iter().map(|&i| values[i]).collect()
        };
        let positions: Vec<[f64; 3]> = fluid.iter().map(|&i| frame.position_m[i]).collect();
        let chosen = frame.field(self.color_by.name()).unwrap_or(&[]);
        let (colours, _) = colours_for(self.color_by.name(), &pick(chosen, &fluid));
        self.log_points("particles/fluid", self.points(&positions, radius), colours)?;
        // Every field's values and colouring on the same entity (component mapping switches).
        let mut values = rerun::DynamicArchetype::new("Fields");
        for (name, v) in &frame.fields {
            let v = pick(v, &fluid);
            let (c, _) = colours_for(name, &v);
            values = values.with_component_from_data(
                interned::<rerun::ComponentIdentifier>(name)?,
                Arc::new(arrow::array::Float64Array::from(v)),
            );
            self.rec.log(
                "particles/fluid",
                &rerun::DynamicArchetype::new(interned::<rerun::ArchetypeName>(
                    &colouring_archetype(name),
                )?)
                .with_component::<rerun::components::Color>("colors", c.into_iter().map(rgb)),
            )?;
        }
        self.rec.log("particles/fluid", &values)?;
        if !self.boundary_logged {
            let boundary: Vec<usize> = (0..frame.len())
                .filter(|&i| !frame.kind[i].is_fluid())
                .collect();
            let positions: Vec<[f64; 3]> = boundary.iter().map(|&i| frame.position_m[i]).collect();
            let kinds = pick(frame.field("kind").unwrap_or(&[]), &boundary);
            let (colours, _) = colours_for("kind", &kinds);
            let batch = self.points(&positions, radius);
            let colours = colours.into_iter().map(rgb);
            match batch {
                PointsBatch::D2(p) => self
                    .rec
                    .log_static("particles/boundary", &p.with_colors(colours))?,
                PointsBatch::D3(p) => self
                    .rec
                    .log_static("particles/boundary", &p.with_colors(colours))?,
            }
            self.boundary_logged = true;
        }
        self.log_cells(sim)
    }

    fn boxes(
        &self,
        path: &str,
        mins: Vec<[f64; 3]>,
        size_m: f64,
        colours: Vec<[u8; 3]>,
    ) -> Result<()> {
        let colours = colours.into_iter().map(rgb);
        let s = size_m as f32;
        if self.dimension == 2 {
            self.rec.log(
                path,
                &rerun::Boxes2D::from_mins_and_sizes(
                    mins.iter().map(|m| [m[0] as f32, m[1] as f32]),
                    std::iter::repeat_n([s, s], mins.len()),
                )
                .with_colors(colours),
            )?;
        } else {
            let centres = mins.iter().map(|m| {
                [
                    m[0] as f32 + 0.5 * s,
                    m[1] as f32 + 0.5 * s,
                    m[2] as f32 + 0.5 * s,
                ]
            });
            self.rec.log(
                path,
                &rerun::Boxes3D::from_centers_and_sizes(
                    centres,
                    std::iter::repeat_n([s, s, s], mins.len()),
                )
                .with_colors(colours),
            )?;
        }
        Ok(())
    }

    fn log_cells(&self, sim: &Simulation) -> Result<()> {
        let index = sim.world.resource::<GridIndex>();
        let grid = &index.grid;
        let (mut mins, mut counts) = (Vec::new(), Vec::new());
        for z in 0..grid.dims[2] {
            for y in 0..grid.dims[1] {
                for x in 0..grid.dims[0] {
                    let c = [x as i32, y as i32, z as i32];
                    let (a, b) = index.cell_range[grid.linear(c)];
                    if b > a {
                        mins.push(cell_min(grid, c, grid.cell_size_m));
                        counts.push((b - a) as f64);
                    }
                }
            }
        }
        let (colours, _) = colours_for("occupancy", &counts);
        self.boxes("cells/occupancy", mins, grid.cell_size_m, colours)?;
        let levels: Vec<CellLevelView> = sim
            .world
            .resource::<systems::pressure_solve::PressureSolverRes>()
            .0
            .cell_levels();
        for (k, level) in levels.iter().enumerate() {
            let mins = level
                .cells
                .iter()
                .map(|(c, _)| cell_min(grid, *c, level.cell_size_m))
                .collect();
            let colours = level.cells.iter().map(|(_, k)| class_colour(*k)).collect();
            self.boxes(
                &format!("cells/level_{}", k + 1),
                mins,
                level.cell_size_m,
                colours,
            )?;
        }
        Ok(())
    }

    /// Per-step time series.
    pub fn log_step(&mut self, sim: &Simulation, scalars: &[(&str, f64)]) -> Result<()> {
        let w = &sim.world;
        let clock = w.resource::<SimClock>();
        self.set_time(clock.step, clock.time_s);
        for (name, v) in scalars {
            self.rec
                .log(format!("scalars/{name}"), &rerun::Scalars::single(*v))?;
        }
        for (name, v) in &w.resource::<ParticleFields>().scalars {
            self.rec
                .log(format!("scalars/user/{name}"), &rerun::Scalars::single(*v))?;
        }
        let log = w.resource::<ProbeLog>();
        if let Some(row) = log.rows.last() {
            if (row[0] - clock.time_s).abs() < 1e-12 {
                for (name, v) in log.names.iter().zip(&row[1..]) {
                    self.rec
                        .log(format!("probes/{name}"), &rerun::Scalars::single(*v))?;
                }
            }
        }
        let timers = w.resource::<StageTimers>();
        for stage in Stage::ALL {
            let s = timers.seconds[stage as usize];
            let dt = s - self.last_stage_s[stage as usize];
            self.last_stage_s[stage as usize] = s;
            self.rec.log(
                format!("timing/{}_s", stage.name()),
                &rerun::Scalars::single(dt),
            )?;
        }
        Ok(())
    }

    /// Flush everything to the file (also done when the recorder is dropped).
    pub fn flush(&self) -> Result<()> {
        self.rec
            .flush_blocking()
            .map_err(|e| anyhow::anyhow!("flushing the Rerun recording: {e}"))
    }
}

/// Rerun interns archetype and component names; names made at run time go through `try_new`.
fn interned<T: TryFrom<String>>(name: &str) -> Result<T>
where
    T::Error: std::fmt::Debug,
{
    T::try_from(name.to_string()).map_err(|e| anyhow::anyhow!("Rerun name {name:?}: {e:?}"))
}

enum PointsBatch {
    D2(rerun::Points2D),
    D3(rerun::Points3D),
}

fn cell_min(grid: &CellGrid, c: [i32; 3], size_m: f64) -> [f64; 3] {
    let mut m = [0.0; 3];
    for k in 0..grid.dim {
        m[k] = grid.origin_m[k] + c[k] as f64 * size_m;
    }
    m
}
