//! The eval job's files, each written atomically: `results.csv` (BOP format, the image's time
//! on each row), `routes.jsonl` (one [`RouteRecord`] per detection) and `stats.json`.

use super::EvalError;
use super::route::RouteRecord;
use std::path::Path;
use x0_bop::results::Estimate;
use x0_protocol::artifacts::SceneStats;

pub(super) fn write(
    out_dir: &Path,
    estimates: &[Estimate],
    routes: &[RouteRecord],
    stats: &SceneStats,
) -> Result<(), EvalError> {
    x0_bop::results::write_results(&out_dir.join("results.csv"), estimates)?;
    let mut jl = String::new();
    for r in routes {
        jl.push_str(&serde_json::to_string(r).expect("serialisable"));
        jl.push('\n');
    }
    let io = |p: &Path, e: std::io::Error| EvalError::Bop(x0_bop::BopError::io(p, e));
    x0_core::fsutil::atomic_write(&out_dir.join("routes.jsonl"), jl.as_bytes())
        .map_err(|e| io(&out_dir.join("routes.jsonl"), e))?;
    x0_core::fsutil::atomic_write(
        &out_dir.join("stats.json"),
        &serde_json::to_vec_pretty(stats).expect("serialisable"),
    )
    .map_err(|e| io(&out_dir.join("stats.json"), e))
}
