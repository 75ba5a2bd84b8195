//! The report's pose gallery: for the first images of each scene, every estimated pose drawn
//! over the test image as its model's silhouette outline, coloured by the route the detection
//! took, and the ground truth's outline in white where the split has GT. The images are PNGs
//! inlined as data URIs, so the report stays one self-contained file.

use super::ReportError;
use crate::records::RunRecords;
use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use x0_bop::image::RgbImage;
use x0_bop::layout::{DatasetLayout, SceneLayout};
use x0_bop::models::Mesh;
use x0_bop::results::Estimate;
use x0_bop::scene::{SceneCamera, SceneGt};
use x0_core::geom::Pose;
use x0_render::{Camera, DrawItem, RenderOptions};

/// Images shown per scene.
pub const IMAGES_PER_SCENE: usize = 2;
/// Gallery images are shrunk by a whole factor to at most this width.
const MAX_WIDTH: u32 = 480;
/// The GT outline's colour.
const GT_COLOUR: [u8; 3] = [255, 255, 255];

/// One drawn image.
#[derive(Clone, Debug, serde::Serialize)]
pub struct GalleryImage {
    pub scene: String,
    pub im_id: u32,
    pub estimates: usize,
    /// Whether GT outlines are drawn.
    pub gt: bool,
    /// The PNG, base64 (left out of `report.json`).
    #[serde(skip)]
    pub png_base64: String,
}

/// The gallery of a run: up to [`IMAGES_PER_SCENE`] images of every eval job that recorded
/// its results, in scene order. Empty where the run names no dataset. A scene whose images
/// or models cannot be read is left out with a warning: the report is about the run, and an
/// image it cannot draw must not keep the rest from being written.
pub fn gallery(records: &RunRecords) -> Result<Vec<GalleryImage>, ReportError> {
    let (Some(dataset), split) = (&records.config.dataset, &records.config.split) else {
        return Ok(Vec::new());
    };
    let layout = DatasetLayout::new(dataset);
    let split = split.as_deref().unwrap_or("test");
    let mut meshes = Meshes::new(&layout);
    let mut out = Vec::new();
    for job in records.jobs.iter().filter(|j| j.kind == "eval") {
        let Some(a) = records.artifact("eval", &job.key, "results.csv") else {
            continue;
        };
        let Ok(scene_id) = job.key.parse::<u32>() else {
            continue;
        };
        let estimates = match x0_bop::results::read_results(&records.artifact_path(a)) {
            Ok(e) => e,
            Err(e) => {
                tracing::warn!("gallery: scene {}: {e}", job.key);
                continue;
            }
        };
        let routes = records
            .artifact("eval", &job.key, "routes.jsonl")
            .map(|a| read_routes(&records.artifact_path(a)))
            .unwrap_or_default();
        let scene = match Scene::open(&job.key, layout.scene_layout(split, scene_id), &routes) {
            Ok(s) => s,
            Err(e) => {
                tracing::warn!("gallery: scene {}: {e}", job.key);
                continue;
            }
        };
        let mut ims: Vec<u32> = estimates.iter().map(|e| e.im_id).collect();
        ims.dedup();
        for im_id in ims.into_iter().take(IMAGES_PER_SCENE) {
            let mine: Vec<&Estimate> = estimates.iter().filter(|e| e.im_id == im_id).collect();
            match scene.draw(im_id, &mine, &mut meshes) {
                Ok(g) => out.push(g),
                Err(e) => tracing::warn!("gallery: scene {} image {im_id}: {e}", job.key),
            }
        }
    }
    Ok(out)
}

/// The route of each estimate, by (image, object, score) as `routes.jsonl` records them.
type Routes = HashMap<(u32, u32, u64), String>;

fn read_routes(path: &Path) -> Routes {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    text.lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter_map(|v| {
            let im = v.get("im_id")?.as_u64()? as u32;
            let obj = v.get("obj_id")?.as_u64()? as u32;
            let score = v.get("score")?.as_f64()?;
            let route = v.get("route")?.as_str()?.to_string();
            Some(((im, obj, score.to_bits()), route))
        })
        .collect()
}

/// The models, read once each.
struct Meshes<'a> {
    layout: &'a DatasetLayout,
    by_id: BTreeMap<u32, Mesh>,
}

impl<'a> Meshes<'a> {
    fn new(layout: &'a DatasetLayout) -> Self {
        Meshes {
            layout,
            by_id: BTreeMap::new(),
        }
    }

    fn load(&mut self, obj_id: u32) -> Result<(), String> {
        if !self.by_id.contains_key(&obj_id) {
            let path = DatasetLayout::model_path(&self.layout.models_dir(), obj_id);
            let mesh = Mesh::read(&path).map_err(|e| e.to_string())?;
            self.by_id.insert(obj_id, mesh);
        }
        Ok(())
    }
}

/// One scene's files, read once for all its drawn images.
struct Scene<'a> {
    key: &'a str,
    dir: SceneLayout,
    cameras: SceneCamera,
    /// The split's GT, where it has any.
    gt: Option<SceneGt>,
    routes: &'a Routes,
}

impl<'a> Scene<'a> {
    fn open(key: &'a str, dir: SceneLayout, routes: &'a Routes) -> Result<Self, String> {
        let cameras =
            x0_bop::scene::read_scene_camera(&dir.scene_camera()).map_err(|e| e.to_string())?;
        let gt_path = dir.scene_gt();
        let gt = if gt_path.is_file() {
            Some(x0_bop::scene::read_scene_gt(&gt_path).map_err(|e| e.to_string())?)
        } else {
            None
        };
        Ok(Scene {
            key,
            dir,
            cameras,
            gt,
            routes,
        })
    }

    fn draw(
        &self,
        im_id: u32,
        estimates: &[&Estimate],
        meshes: &mut Meshes,
    ) -> Result<GalleryImage, String> {
        let path = self
            .dir
            .find_colour_image(im_id)
            .map_err(|e| e.to_string())?;
        let mut img = RgbImage::read(&path).map_err(|e| e.to_string())?;
        let k = x0_bop::scene::camera_k(&self.dir.scene_camera(), &self.cameras, im_id)
            .map_err(|e| e.to_string())?;
        let cam = Camera::from_k(&k, img.width, img.height);
        let gt: Vec<(u32, Pose)> = (self.gt.as_ref())
            .and_then(|gt| gt.get(&im_id))
            .into_iter()
            .flatten()
            .filter(|g| !g.is_placeholder())
            .map(|g| (g.obj_id, g.pose()))
            .collect();
        let est: Vec<(u32, Pose)> = estimates.iter().map(|e| (e.obj_id, e.pose())).collect();
        for (obj, _) in gt.iter().chain(&est) {
            meshes.load(*obj)?;
        }
        let gt_colours = vec![GT_COLOUR; gt.len()];
        outline(&mut img, &cam, meshes, &gt, &gt_colours);
        let colours: Vec<[u8; 3]> = estimates
            .iter()
            .map(|e| {
                let route = self.routes.get(&(e.im_id, e.obj_id, e.score.to_bits()));
                let c = super::route_colour(route.map_or("none", String::as_str));
                [c.0, c.1, c.2]
            })
            .collect();
        outline(&mut img, &cam, meshes, &est, &colours);
        let img = shrink(&img, img.width.div_ceil(MAX_WIDTH).max(1));
        let png = img.png_bytes().ok_or("PNG encoding failed")?;
        Ok(GalleryImage {
            scene: self.key.to_string(),
            im_id,
            estimates: estimates.len(),
            gt: !gt.is_empty(),
            png_base64: base64_encode(&png),
        })
    }
}

/// Draws the outline of each posed model (2 px wide, inside its silhouette) in its colour.
/// Each model is rendered alone, so an outline is its whole silhouette's, occluded or not.
fn outline(
    img: &mut RgbImage,
    cam: &Camera,
    meshes: &Meshes,
    posed: &[(u32, Pose)],
    colours: &[[u8; 3]],
) {
    let opts = RenderOptions {
        color: false,
        ..Default::default()
    };
    let (w, h) = (img.width as usize, img.height as usize);
    for ((obj, pose), colour) in posed.iter().zip(colours) {
        let Some(mesh) = meshes.by_id.get(obj) else {
            continue;
        };
        let item = DrawItem {
            mesh,
            texture: None,
            cam_from_model: *pose,
            id: 0,
        };
        let frame = x0_render::render(cam, &[item], &opts);
        let on = |x: i64, y: i64| {
            x >= 0 && y >= 0 && (x as usize) < w && (y as usize) < h && {
                frame.id[y as usize * w + x as usize] >= 0
            }
        };
        for y in 0..h as i64 {
            for x in 0..w as i64 {
                let edge = on(x, y)
                    && [
                        (-2, 0),
                        (2, 0),
                        (0, -2),
                        (0, 2),
                        (-1, 0),
                        (1, 0),
                        (0, -1),
                        (0, 1),
                    ]
                    .iter()
                    .any(|(dx, dy)| !on(x + dx, y + dy));
                if edge {
                    let i = (y as usize * w + x as usize) * 3;
                    img.data[i..i + 3].copy_from_slice(colour);
                }
            }
        }
    }
}

/// `img` shrunk by `f` (box filter; 1 = unchanged).
pub(super) fn shrink(img: &RgbImage, f: u32) -> RgbImage {
    if f <= 1 {
        return img.clone();
    }
    let (w, h) = (img.width / f, img.height / f);
    let mut out = RgbImage::new(w, h);
    for y in 0..h {
        for x in 0..w {
            for c in 0..3 {
                let mut sum = 0u32;
                for dy in 0..f {
                    for dx in 0..f {
                        let i = (((y * f + dy) * img.width + x * f + dx) * 3 + c) as usize;
                        sum += img.data[i] as u32;
                    }
                }
                out.data[((y * w + x) * 3 + c) as usize] = (sum / (f * f)) as u8;
            }
        }
    }
    out
}

/// Standard base64 with padding (RFC 4648), for the data URIs.
pub fn base64_encode(bytes: &[u8]) -> String {
    const ALPHABET: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut s = String::with_capacity(bytes.len().div_ceil(3) * 4);
    for chunk in bytes.chunks(3) {
        let b = [
            chunk[0],
            *chunk.get(1).unwrap_or(&0),
            *chunk.get(2).unwrap_or(&0),
        ];
        let n = (b[0] as u32) << 16 | (b[1] as u32) << 8 | b[2] as u32;
        for k in 0..4 {
            if k <= chunk.len() {
                s.push(ALPHABET[(n >> (18 - 6 * k) & 63) as usize] as char);
            } else {
                s.push('=');
            }
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn base64_is_rfc_4648() {
        assert_eq!(base64_encode(b""), "");
        assert_eq!(base64_encode(b"f"), "Zg==");
        assert_eq!(base64_encode(b"fo"), "Zm8=");
        assert_eq!(base64_encode(b"foo"), "Zm9v");
        assert_eq!(base64_encode(b"foobar"), "Zm9vYmFy");
        assert_eq!(base64_encode(&[0xff, 0xfe, 0x00]), "//4A");
    }

    #[test]
    fn shrinking_averages_boxes() {
        let mut img = RgbImage::new(4, 2);
        for (i, v) in img.data.iter_mut().enumerate() {
            *v = if (i / 3) % 2 == 0 { 200 } else { 100 };
        }
        let s = shrink(&img, 2);
        assert_eq!((s.width, s.height), (2, 1));
        assert!(s.data.iter().all(|&v| v == 150), "{:?}", s.data);
    }
}
