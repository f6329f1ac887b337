//! ParaView output: one VTK XML unstructured-grid file (`.vtu`, vertex cells) per frame under
//! `frames/`, written by the vtkio crate, and a `particles.pvd` collection that lists them with
//! their simulated times, so ParaView opens the whole series as one time-dependent source.

use super::frame::Frame;
use anyhow::{Context, Result};
use std::path::{Path, PathBuf};
use vtkio::model::{
    Attribute, Attributes, ByteOrder, CellType, Cells, DataSet, UnstructuredGridPiece, Version,
    VertexNumbers, Vtk,
};

pub const PVD_FILE: &str = "particles.pvd";
pub const FRAME_DIR: &str = "frames";

pub fn frame_file_name(step: u64) -> String {
    format!("particles_{step:07}.vtu")
}

/// The VTK data set of a frame: every particle a vertex cell; point data: velocity (3
/// components, m/s) and every scalar field of the frame.
pub fn frame_to_vtk(frame: &Frame) -> Vtk {
    let n = frame.len();
    let points: Vec<f64> = frame.position_m.iter().flatten().copied().collect();
    let velocity: Vec<f64> = frame.velocity_m_s.iter().flatten().copied().collect();
    let mut point = vec![Attribute::vectors("velocity_m_s").with_data(velocity)];
    for (name, values) in &frame.fields {
        point.push(Attribute::scalars(name.as_str(), 1).with_data(values.clone()));
    }
    Vtk {
        version: Version::new_xml(1, 0),
        title: format!("isph step {} t = {} s", frame.step, frame.time_s),
        byte_order: ByteOrder::LittleEndian,
        file_path: None,
        data: DataSet::inline(UnstructuredGridPiece {
            points: points.into(),
            cells: Cells {
                cell_verts: VertexNumbers::XML {
                    connectivity: (0..n as u64).collect(),
                    offsets: (1..=n as u64).collect(),
                },
                types: vec![CellType::Vertex; n],
            },
            data: Attributes {
                point,
                cell: Vec::new(),
            },
        }),
    }
}

/// Writes the frames of one run folder and keeps its `.pvd` up to date.
pub struct VtkSeries {
    dir: PathBuf,
    /// (step, time in s) of the frames written, in order.
    frames: Vec<(u64, f64)>,
}

impl VtkSeries {
    /// Continue the series of `dir` after the frames already listed (empty for a new run).
    pub fn new(dir: &Path, frames: Vec<(u64, f64)>) -> Result<Self> {
        let frame_dir = dir.join(FRAME_DIR);
        std::fs::create_dir_all(&frame_dir)
            .with_context(|| format!("creating {}", frame_dir.display()))?;
        Ok(Self {
            dir: dir.to_path_buf(),
            frames,
        })
    }

    pub fn write(&mut self, frame: &Frame) -> Result<()> {
        let path = self.dir.join(FRAME_DIR).join(frame_file_name(frame.step));
        frame_to_vtk(frame)
            .export(&path)
            .map_err(|e| anyhow::anyhow!("writing {}: {e:?}", path.display()))?;
        self.frames.retain(|(s, _)| *s != frame.step);
        self.frames.push((frame.step, frame.time_s));
        self.write_pvd()
    }

    fn write_pvd(&self) -> Result<()> {
        let mut xml = String::from(
            "<?xml version=\"1.0\"?>\n<VTKFile type=\"Collection\" version=\"0.1\" byte_order=\"LittleEndian\">\n  <Collection>\n",
        );
        for (step, t) in &self.frames {
            xml.push_str(&format!(
                "    <DataSet timestep=\"{t:.9e}\" group=\"\" part=\"0\" file=\"{FRAME_DIR}/{}\"/>\n",
                frame_file_name(*step)
            ));
        }
        xml.push_str("  </Collection>\n</VTKFile>\n");
        // Atomic: ParaView (or a killed run) never sees half a collection.
        let path = self.dir.join(PVD_FILE);
        let tmp = self.dir.join(format!("{PVD_FILE}.tmp"));
        std::fs::write(&tmp, xml).with_context(|| format!("writing {}", tmp.display()))?;
        std::fs::rename(&tmp, &path).with_context(|| format!("writing {}", path.display()))
    }
}
