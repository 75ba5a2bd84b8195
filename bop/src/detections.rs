//! Default detections: the COCO-style `bop22` results JSON (BOP 2022+ default detections), with RLE masks
//! in the toolkit's uncompressed form or COCO's compressed string form.

use super::{BopError, Result, read_json, write_json};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Run-length counts: uncompressed integers, or COCO's compressed string.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum RleCounts {
    Uncompressed(Vec<u64>),
    Compressed(String),
}

/// A binary mask as COCO RLE: column-major runs starting with a run of zeros.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Rle {
    pub counts: RleCounts,
    /// `[height, width]`.
    pub size: [u32; 2],
}

/// One detection of the `bop22` JSON.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Detection {
    pub scene_id: u32,
    pub image_id: u32,
    /// The object id.
    pub category_id: u32,
    pub score: f64,
    /// `[x, y, w, h]` in pixels.
    pub bbox: [f64; 4],
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub segmentation: Option<Rle>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub time: Option<f64>,
}

impl Rle {
    /// Encode a row-major mask (`mask[y * width + x]`) in the toolkit's uncompressed form.
    pub fn encode(mask: &[bool], width: u32, height: u32) -> Rle {
        assert_eq!(mask.len(), (width * height) as usize);
        let mut counts = Vec::new();
        let mut current = false;
        let mut run = 0u64;
        for x in 0..width {
            for y in 0..height {
                let v = mask[(y * width + x) as usize];
                if v != current {
                    counts.push(run);
                    run = 0;
                    current = v;
                }
                run += 1;
            }
        }
        counts.push(run);
        Rle {
            counts: RleCounts::Uncompressed(counts),
            size: [height, width],
        }
    }

    /// Uncompressed counts, decoding the COCO string form if needed.
    pub fn counts(&self) -> std::result::Result<Vec<u64>, String> {
        match &self.counts {
            RleCounts::Uncompressed(c) => Ok(c.clone()),
            RleCounts::Compressed(s) => decode_coco_string(s),
        }
    }

    /// Decode to a row-major mask; checks that the runs cover exactly height·width pixels.
    pub fn decode(&self) -> std::result::Result<Vec<bool>, String> {
        let [h, w] = self.size;
        let n = h as u64 * w as u64;
        if n > crate::MAX_PIXELS {
            return Err(format!(
                "RLE size {h}x{w} is {n} pixels; at most {} are decoded",
                crate::MAX_PIXELS
            ));
        }
        let counts = self.counts()?;
        // Checked: runs that wrap a u64 must not pass for a mask of the right size.
        let total = counts
            .iter()
            .try_fold(0u64, |a, &c| a.checked_add(c))
            .ok_or_else(|| "RLE runs sum past 2^64 pixels".to_string())?;
        if total != n {
            return Err(format!(
                "RLE runs cover {total} pixels; expected height*width = {h}*{w} = {n}"
            ));
        }
        let mut mask = vec![false; n as usize];
        let mut idx = 0u64;
        let mut v = false;
        for c in counts {
            if v {
                for k in idx..idx + c {
                    let (x, y) = (k / h as u64, k % h as u64);
                    mask[(y * w as u64 + x) as usize] = true;
                }
            }
            idx += c;
            v = !v;
        }
        Ok(mask)
    }

    /// The same mask in COCO's compressed string form.
    pub fn compressed(&self) -> std::result::Result<Rle, String> {
        Ok(Rle {
            counts: RleCounts::Compressed(encode_coco_string(&self.counts()?)),
            size: self.size,
        })
    }
}

/// COCO `rleToString`: LEB128-like 5-bit groups, each count after the second stored as the
/// difference to the count two places before.
fn encode_coco_string(counts: &[u64]) -> String {
    let mut s = String::new();
    for i in 0..counts.len() {
        let mut x = counts[i] as i64;
        if i > 2 {
            x -= counts[i - 2] as i64;
        }
        loop {
            let mut c = x & 0x1f;
            x >>= 5;
            let more = if c & 0x10 != 0 { x != -1 } else { x != 0 };
            if more {
                c |= 0x20;
            }
            s.push((c as u8 + 48) as char);
            if !more {
                break;
            }
        }
    }
    s
}

fn decode_coco_string(s: &str) -> std::result::Result<Vec<u64>, String> {
    let bytes = s.as_bytes();
    let mut counts: Vec<i64> = Vec::new();
    let mut p = 0;
    while p < bytes.len() {
        let mut x: i64 = 0;
        let mut k = 0;
        loop {
            let Some(&b) = bytes.get(p) else {
                return Err("compressed RLE string ends inside a count".into());
            };
            if !(48..48 + 64).contains(&b) {
                return Err(format!(
                    "compressed RLE string has an invalid character {:?}",
                    b as char
                ));
            }
            let c = (b - 48) as i64;
            x |= (c & 0x1f).checked_shl(5 * k).unwrap_or(0);
            p += 1;
            k += 1;
            if c & 0x20 == 0 {
                if c & 0x10 != 0 {
                    // Sign extension; past 64 bits there is nothing left to extend.
                    x |= (-1i64).checked_shl(5 * k).unwrap_or(0);
                }
                break;
            }
            if k > 12 {
                return Err("compressed RLE count too long".into());
            }
        }
        let m = counts.len();
        if m > 2 {
            x = x
                .checked_add(counts[m - 2])
                .ok_or("compressed RLE count overflows")?;
        }
        if x < 0 {
            return Err(format!("compressed RLE decodes to a negative run ({x})"));
        }
        counts.push(x);
    }
    Ok(counts.into_iter().map(|c| c as u64).collect())
}

/// Read a `bop22` detections JSON and check what the toolkit's `check_coco_results` checks:
/// non-empty list, typed keys, one time per image, and that masks decode.
pub fn read_detections(path: &Path) -> Result<Vec<Detection>> {
    let dets: Vec<Detection> = read_json(path)?;
    if dets.is_empty() {
        return Err(BopError::invalid(path, "the detections list is empty"));
    }
    let mut times = std::collections::BTreeMap::new();
    for (i, d) in dets.iter().enumerate() {
        if !d.score.is_finite() {
            return Err(BopError::json(
                path,
                format!("[{i}].score"),
                "expected a finite score",
            ));
        }
        if let Some(seg) = &d.segmentation {
            seg.decode()
                .map_err(|m| BopError::json(path, format!("[{i}].segmentation"), m))?;
        }
        if let Some(t) = d.time {
            let prev = *times.entry((d.scene_id, d.image_id)).or_insert(t);
            if (prev - t).abs() > 1e-3 {
                return Err(BopError::json(
                    path,
                    format!("[{i}].time"),
                    format!(
                        "scene {} image {} has times {prev} and {t}; expected one time per image",
                        d.scene_id, d.image_id
                    ),
                ));
            }
        }
    }
    Ok(dets)
}

pub fn write_detections(path: &Path, dets: &[Detection]) -> Result<()> {
    write_json(path, &dets)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mask() -> (Vec<bool>, u32, u32) {
        let (w, h) = (7u32, 5u32);
        let m = (0..w * h)
            .map(|i| {
                let (x, y) = (i % w, i / w);
                (x + 2 * y) % 3 == 0 || (x > 4 && y > 2)
            })
            .collect();
        (m, w, h)
    }

    #[test]
    fn rle_round_trip_both_forms() {
        let (m, w, h) = mask();
        let rle = Rle::encode(&m, w, h);
        assert_eq!(rle.decode().unwrap(), m);
        let c = rle.compressed().unwrap();
        assert!(matches!(c.counts, RleCounts::Compressed(_)));
        assert_eq!(c.decode().unwrap(), m);
        // First pixel set: the zero-run is 0 long.
        let mut m2 = vec![false; 6];
        m2[0] = true;
        let r2 = Rle::encode(&m2, 3, 2);
        assert_eq!(r2.counts().unwrap(), vec![0, 1, 5]);
    }

    #[test]
    fn coco_string_known_value() {
        // 2x2 mask, column-major [0,1,1,0]: counts [1,2,1].
        let rle = Rle {
            counts: RleCounts::Uncompressed(vec![1, 2, 1]),
            size: [2, 2],
        };
        let c = rle.compressed().unwrap();
        assert_eq!(c.counts, RleCounts::Compressed("121".into()));
        let big = Rle {
            counts: RleCounts::Uncompressed(vec![100, 3000, 5, 40000]),
            size: [1, 43105],
        };
        assert_eq!(
            big.compressed().unwrap().counts().unwrap(),
            vec![100, 3000, 5, 40000]
        );
    }

    #[test]
    fn detections_round_trip_and_bad_mask() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("d.json");
        let (m, w, h) = mask();
        let d = Detection {
            scene_id: 1,
            image_id: 2,
            category_id: 3,
            score: 0.9,
            bbox: [1.0, 2.0, 3.0, 4.0],
            segmentation: Some(Rle::encode(&m, w, h)),
            time: Some(0.5),
        };
        write_detections(&p, std::slice::from_ref(&d)).unwrap();
        assert_eq!(read_detections(&p).unwrap(), vec![d.clone()]);
        let mut bad = d;
        bad.segmentation = Some(Rle {
            counts: RleCounts::Uncompressed(vec![1, 2]),
            size: [5, 7],
        });
        write_detections(&p, &[bad]).unwrap();
        let msg = read_detections(&p).unwrap_err().to_string();
        assert!(
            msg.contains("[0].segmentation") && msg.contains("35"),
            "{msg}"
        );
    }
}
