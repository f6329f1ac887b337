//! Reading a Rerun recording back with Rerun's own decoder (re_log_encoding), for the tests.
#![allow(dead_code)]

use isph::output::recording::APPLICATION_ID;
use rerun::external::arrow::array::{Array, Float64Array};
use rerun::log::{Chunk, LogMsg};
use std::collections::BTreeMap;
use std::path::Path;

/// One component column of one entity, over all chunks: per row, the step (None if static),
/// the number of instances, and the values when they are f64.
#[derive(Debug, Default, Clone)]
pub struct Column {
    pub rows: Vec<(Option<i64>, usize, Vec<f64>)>,
}

/// entity path (without the leading '/') -> component ("Archetype:field") -> column.
pub type Recording = BTreeMap<String, BTreeMap<String, Column>>;

pub fn read_recording(path: &Path) -> (Recording, Vec<String>) {
    let file = std::io::BufReader::new(std::fs::File::open(path).expect("recording exists"));
    let mut out = Recording::new();
    let mut timelines = std::collections::BTreeSet::new();
    let mut app_ids = Vec::new();
    for msg in re_log_encoding::DecoderApp::decode_lazy(file) {
        let msg = msg.expect("the recording decodes");
        match &msg {
            LogMsg::SetStoreInfo(info) => {
                app_ids.push(info.info.application_id().to_string());
            }
            LogMsg::ArrowMsg(_, arrow_msg) => {
                let chunk = Chunk::from_arrow_msg(arrow_msg).expect("chunk");
                for name in chunk.timelines().keys() {
                    timelines.insert(name.to_string());
                }
                let steps: Option<Vec<i64>> = chunk
                    .timelines()
                    .iter()
                    .find(|(n, _)| n.as_str() == "step")
                    .map(|(_, c)| c.times_raw().to_vec());
                let entity = chunk.entity_path().to_string();
                let entity = entity.trim_start_matches('/').to_string();
                for col in chunk.components().0.values() {
                    let name = col.descriptor.component.to_string();
                    let column = out
                        .entry(entity.clone())
                        .or_default()
                        .entry(name)
                        .or_default();
                    for r in 0..col.list_array.len() {
                        if col.list_array.is_null(r) {
                            continue;
                        }
                        let values = col.list_array.value(r);
                        let floats = values
                            .as_any()
                            .downcast_ref::<Float64Array>()
                            .map(|a| a.values().to_vec())
                            .unwrap_or_default();
                        column
                            .rows
                            .push((steps.as_ref().map(|s| s[r]), values.len(), floats));
                    }
                }
            }
            LogMsg::BlueprintActivationCommand(_) => {}
        }
    }
    assert!(
        app_ids.iter().all(|a| a == APPLICATION_ID),
        "application ids {app_ids:?}"
    );
    (out, timelines.into_iter().collect())
}
