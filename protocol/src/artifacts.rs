//! The schemas of artifacts that readers other than the job that wrote them parse: an eval
//! job's `stats.json` (read by `x0 report`).

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// An eval job's `stats.json`: the scene's counts, routes and stage times.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct SceneStats {
    pub scene_id: u32,
    pub images: usize,
    pub detections: usize,
    pub estimates: usize,
    pub routes: BTreeMap<String, usize>,
    pub seconds_per_image: f64,
    pub stage_ms: BTreeMap<String, f64>,
    /// The temporal closing pass: estimates whose smoothed pose was kept, of those tracked.
    #[serde(default)]
    pub smoothed: Option<(usize, usize)>,
    /// Of those, the frames whose own rotation the window's majority overruled: kept, of
    /// those proposed.
    #[serde(default)]
    pub overruled: Option<(usize, usize)>,
    /// The engine's work summed over the scene's detections (each one's is in
    /// `routes.jsonl`): renders; on a GPU, kernel launches, uploads and reads with bytes.
    #[serde(default)]
    pub device: x0_core::counts::DeviceCounts,
}
