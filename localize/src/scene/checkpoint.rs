//! The eval job's checkpoints: one record per image done (`image-IMID.x0ck`), holding what
//! the scene's run added for that image (its estimates, route records and the coarse
//! confidences that calibrate ε) and the counts after it, sealed with the fingerprint of the
//! job's inputs (its parameters and every needed object's onboarding artifacts). A resumed
//! attempt reads the records in the scene's image order up to the first missing or refused
//! one and goes on from the image after it, so the scene's outputs are those of an
//! uninterrupted run (each image's time is the one measured when it ran).
//!
//! Video scenes with the temporal block on are not resumed: the tracks and the closing
//! pass's crops are not saved, so such a scene starts again at its first image.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};
use x0_bop::results::Estimate;
use x0_core::checkpoint::{Checkpoints, Fingerprint};
use x0_protocol::artifacts::SceneStats;

use super::route::RouteRecord;
use super::run::SceneRun;
use super::{EvalError, EvalParams};

/// One estimate as a record holds it: its numbers as their bits, since JSON's shortest
/// decimal does not always parse back to the same float (the route records, which feed only
/// reports, are kept as they are).
#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Row {
    obj_id: u32,
    score: u64,
    r: [u64; 9],
    t: [u64; 3],
    time: u64,
}

impl Row {
    fn of(e: &Estimate) -> Row {
        Row {
            obj_id: e.obj_id,
            score: e.score.to_bits(),
            r: e.r.map(f64::to_bits),
            t: e.t.map(f64::to_bits),
            time: e.time.to_bits(),
        }
    }

    fn estimate(&self, scene_id: u32, im_id: u32) -> Estimate {
        Estimate {
            scene_id,
            im_id,
            obj_id: self.obj_id,
            score: f64::from_bits(self.score),
            r: self.r.map(f64::from_bits),
            t: self.t.map(f64::from_bits),
            time: f64::from_bits(self.time),
        }
    }
}

/// What one image added to the scene's run, and the counts after it.
#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct ImageRecord {
    im_id: u32,
    estimates: Vec<Row>,
    routes: Vec<RouteRecord>,
    /// (object, C's bits) of the detections that went the whole coarse path.
    full_path_c: Vec<(u32, u64)>,
    stats: SceneStats,
    /// The scene's time up to the end of this image, over every attempt (s).
    elapsed_s: f64,
}

/// The scene's state at the start of an image, to compute what the image added.
pub(super) struct Mark {
    estimates: usize,
    routes: usize,
    full_path_c: BTreeMap<u32, usize>,
}

/// What a resumed attempt takes over: the images done and the time they took.
#[derive(Default)]
pub(super) struct Resumed {
    pub images: usize,
    pub elapsed_s: f64,
}

/// The scene's checkpoints: where they are and the inputs they must have been made from.
pub(super) struct SceneCheckpoints<'a> {
    pub store: &'a Checkpoints,
    pub fingerprint: Fingerprint,
}

fn name(im_id: u32) -> String {
    format!("image-{im_id:06}.x0ck")
}

/// The job's inputs: its parameters and the artifacts of every object it needs.
pub(super) fn fingerprint(
    p: &EvalParams,
    onboarding_dir: &Path,
    objects: &std::collections::BTreeSet<u32>,
) -> Result<Fingerprint, EvalError> {
    let mut parts = vec![
        b"x0 eval scene v1".to_vec(),
        serde_json::to_vec(p).expect("parameters serialise"),
    ];
    for o in objects {
        for f in ["gaussians.ply", "bank.x0fb"] {
            let path = onboarding_dir.join(format!("obj_{o:06}")).join(f);
            let digest = x0_core::fsutil::sha256_file(&path)
                .map_err(|e| EvalError::Bop(x0_bop::BopError::io(&path, e)))?;
            parts.push(digest.into_bytes());
        }
    }
    let refs: Vec<&[u8]> = parts.iter().map(Vec::as_slice).collect();
    Ok(Fingerprint::of(&refs))
}

impl SceneCheckpoints<'_> {
    /// Take over the records of `images` (in the scene's order) up to the first missing or
    /// refused one: their estimates, routes, calibration and counts go into `run`.
    pub fn resume(&self, images: &[u32], run: &mut SceneRun, log: &dyn Fn(&str)) -> Resumed {
        let mut done = Resumed::default();
        for &im_id in images {
            let Some(rec) = self.read(im_id, log) else {
                break;
            };
            let scene_id = run.p.scene_id;
            run.estimates
                .extend(rec.estimates.iter().map(|e| e.estimate(scene_id, im_id)));
            run.routes.extend(rec.routes);
            for (o, c) in rec.full_path_c {
                run.full_path_c
                    .entry(o)
                    .or_default()
                    .push(f64::from_bits(c));
            }
            run.stats = rec.stats;
            done = Resumed {
                images: done.images + 1,
                elapsed_s: rec.elapsed_s,
            };
        }
        if done.images > 0 {
            log(&format!(
                "resuming the scene after {} of {} images (checkpoints in {})",
                done.images,
                images.len(),
                self.store.root.display()
            ));
        }
        done
    }

    /// The newest whole record of `im_id` made from these inputs.
    fn read(&self, im_id: u32, log: &dyn Fn(&str)) -> Option<ImageRecord> {
        for path in self.store.find(&name(im_id)) {
            let rec = x0_core::checkpoint::read(&path, &self.fingerprint)
                .and_then(|b| serde_json::from_slice::<ImageRecord>(&b).map_err(|e| e.to_string()));
            match rec {
                Ok(r) if r.im_id == im_id => return Some(r),
                Ok(r) => log(&format!(
                    "checkpoint {} is of image {}, not {im_id}; not used",
                    path.display(),
                    r.im_id
                )),
                Err(e) => log(&format!("checkpoint {} not used: {e}", path.display())),
            }
        }
        None
    }

    /// Save what image `im_id` added to `run` since `mark` (best effort: a failed write is
    /// logged and the scene goes on).
    pub fn save(
        &self,
        im_id: u32,
        run: &SceneRun,
        mark: &Mark,
        elapsed_s: f64,
        log: &dyn Fn(&str),
    ) {
        let mut full_path_c = Vec::new();
        for (o, cs) in &run.full_path_c {
            let from = mark.full_path_c.get(o).copied().unwrap_or(0);
            full_path_c.extend(cs[from..].iter().map(|c| (*o, c.to_bits())));
        }
        let rec = ImageRecord {
            im_id,
            estimates: run.estimates[mark.estimates..]
                .iter()
                .map(Row::of)
                .collect(),
            routes: run.routes[mark.routes..].to_vec(),
            full_path_c,
            stats: run.stats.clone(),
            elapsed_s,
        };
        let bytes = serde_json::to_vec(&rec).expect("a record serialises");
        if let Err(e) = self.store.write(&name(im_id), &self.fingerprint, &bytes) {
            log(&format!(
                "could not save image {im_id}'s checkpoint in {}: {e}",
                self.store.own_dir().display()
            ));
        }
    }
}

impl Mark {
    pub fn of(run: &SceneRun) -> Mark {
        Mark {
            estimates: run.estimates.len(),
            routes: run.routes.len(),
            full_path_c: run.full_path_c.iter().map(|(o, c)| (*o, c.len())).collect(),
        }
    }
}
