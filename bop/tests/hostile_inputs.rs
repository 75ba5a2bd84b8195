//! Hostile and corrupt inputs: every reader of a file a user or a worker hands us (PLY, PNG,
//! detections JSON with RLE masks, the dataset JSON files, results CSV) must answer with an error that
//! names the file, never a panic or an abort, whatever the file claims about its own size.
//!
//! Two parts: the sizes the reliability audit found (a PLY claiming 1e17 vertices or a 4e9-long
//! list, a PNG header of 200000² 16-bit pixels, an RLE of 300000² pixels, RLE runs whose sum
//! wraps a u64), and a seeded mutation loop over valid files of each kind (byte flips,
//! truncations, repeated spans, numbers swapped for huge ones), bounded to half a second per
//! reader.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use x0_bop::BopError;
use x0_bop::image::{Gray16Image, Mask, RgbImage};
use x0_bop::ply::Ply;

/// A small xorshift generator: the loop is the same on every run.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }

    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

/// Numbers a hostile header or JSON may put where a size goes.
const HUGE: [&str; 6] = [
    "100000000000000000",
    "18446744073709551615",
    "3000000000",
    "4000000000",
    "4294967295",
    "-1",
];

/// One mutation of `bytes`.
fn mutate(rng: &mut Rng, bytes: &[u8]) -> Vec<u8> {
    let mut out = bytes.to_vec();
    if out.is_empty() {
        return out;
    }
    match rng.below(5) {
        0 => {
            for _ in 0..1 + rng.below(8) {
                let i = rng.below(out.len());
                out[i] = rng.next() as u8;
            }
        }
        1 => out.truncate(rng.below(out.len())),
        2 => {
            let (a, n) = (rng.below(out.len()), 1 + rng.below(64));
            let span: Vec<u8> = out[a..(a + n).min(out.len())].to_vec();
            let at = rng.below(out.len());
            out.splice(at..at, span);
        }
        3 => {
            // A run of digits replaced by a huge number.
            let digits: Vec<usize> = (0..out.len())
                .filter(|&i| out[i].is_ascii_digit())
                .collect();
            if let Some(&i) = digits.get(rng.below(digits.len())) {
                let end = (i..out.len())
                    .find(|&j| !out[j].is_ascii_digit())
                    .unwrap_or(out.len());
                let start = (0..=i)
                    .rev()
                    .take_while(|&j| out[j].is_ascii_digit())
                    .last()
                    .unwrap_or(i);
                out.splice(start..end, HUGE[rng.below(HUGE.len())].bytes());
            }
        }
        _ => {
            let i = rng.below(out.len());
            out.insert(i, rng.next() as u8);
        }
    }
    out
}

/// A reader under test: `Ok` or an error naming the file.
type Reader = fn(&Path) -> x0_bop::Result<()>;

/// The error must name the file.
fn names_file(e: &BopError, path: &Path) {
    let name = path.file_name().unwrap().to_string_lossy().to_string();
    let text = e.to_string();
    assert!(text.contains(&name), "error does not name {name}: {text}");
}

/// Run `read` over mutations of `seed` for about `budget`; every error must name the file.
/// Returns how many inputs were tried and how many were refused.
fn fuzz(
    dir: &Path,
    name: &str,
    seed: &[u8],
    budget: Duration,
    read: impl Fn(&Path) -> x0_bop::Result<()>,
) -> (usize, usize) {
    let path = dir.join(name);
    let mut rng = Rng(0x9e37_79b9_7f4a_7c15 ^ name.len() as u64);
    let (mut tried, mut refused) = (0, 0);
    let start = Instant::now();
    while start.elapsed() < budget || tried < 50 {
        let mut bytes = mutate(&mut rng, seed);
        if rng.below(3) == 0 {
            bytes = mutate(&mut rng, &bytes);
        }
        std::fs::write(&path, &bytes).unwrap();
        let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| read(&path)));
        match outcome {
            Ok(Ok(())) => {}
            Ok(Err(e)) => {
                names_file(&e, &path);
                refused += 1;
            }
            Err(_) => {
                let keep = dir.join(format!("{name}.panic"));
                std::fs::copy(&path, &keep).unwrap();
                panic!("{name}: the reader panicked on input {tried} (kept as {keep:?})");
            }
        }
        tried += 1;
    }
    (tried, refused)
}

fn budget() -> Duration {
    Duration::from_millis(500)
}

fn tmp() -> tempfile::TempDir {
    tempfile::tempdir().unwrap()
}

fn write(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

#[test]
fn a_ply_header_claiming_more_rows_than_the_body_holds_is_refused_before_allocating() {
    let dir = tmp();
    for count in ["100000000000000000", "18446744073709551615", "3000000000"] {
        let text = format!(
            "ply\nformat binary_little_endian 1.0\nelement vertex {count}\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
        );
        let p = write(dir.path(), "claims.ply", text.as_bytes());
        let e = Ply::read(&p).expect_err("a body of 0 bytes cannot hold the rows");
        names_file(&e, &p);
        assert!(e.to_string().contains(count), "{e}");
    }
    let list = "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nelement face 1\nproperty list uchar uint vertex_indices\nend_header\n0\n4000000000 1 2 3\n";
    let p = write(dir.path(), "list.ply", list.as_bytes());
    names_file(&Ply::read(&p).expect_err("the list is short"), &p);
}

/// A PNG with a valid IHDR (CRC included) of `w`×`h` 16-bit grey pixels and one empty IDAT.
fn png_claiming(w: u32, h: u32) -> Vec<u8> {
    fn chunk(out: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]) {
        out.extend_from_slice(&(data.len() as u32).to_be_bytes());
        let body: Vec<u8> = kind.iter().chain(data).copied().collect();
        out.extend_from_slice(&body);
        out.extend_from_slice(&crc32(&body).to_be_bytes());
    }
    let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
    let mut ihdr = Vec::new();
    ihdr.extend_from_slice(&w.to_be_bytes());
    ihdr.extend_from_slice(&h.to_be_bytes());
    ihdr.extend_from_slice(&[16, 0, 0, 0, 0]);
    chunk(&mut out, b"IHDR", &ihdr);
    chunk(
        &mut out,
        b"IDAT",
        &[0x78, 0x9c, 0x03, 0x00, 0x00, 0x00, 0x00, 0x01],
    );
    chunk(&mut out, b"IEND", &[]);
    out
}

fn crc32(bytes: &[u8]) -> u32 {
    let mut c = 0xffff_ffffu32;
    for &b in bytes {
        c ^= b as u32;
        for _ in 0..8 {
            c = if c & 1 != 0 {
                0xedb8_8320 ^ (c >> 1)
            } else {
                c >> 1
            };
        }
    }
    !c
}

#[test]
fn a_png_header_claiming_a_huge_frame_is_refused_before_allocating() {
    let dir = tmp();
    for (w, h) in [(200_000, 200_000), (16_384, 16_385), (100_000, 1_000)] {
        let p = write(dir.path(), "depth.png", &png_claiming(w, h));
        let e = Gray16Image::read_png(&p).expect_err("no such frame fits the file");
        names_file(&e, &p);
        assert!(e.to_string().contains(&format!("{w}x{h}")), "{e}");
    }
}

#[test]
fn rle_masks_claiming_huge_sizes_or_wrapping_runs_are_refused() {
    let dir = tmp();
    let det = |seg: &str| {
        format!(
            r#"[{{"scene_id": 1, "image_id": 0, "category_id": 1, "score": 0.9, "bbox": [0, 0, 2, 2], "segmentation": {seg}}}]"#
        )
    };
    let cases = [
        // 300000² pixels, runs that cover them exactly.
        r#"{"counts": [90000000000], "size": [300000, 300000]}"#,
        // Runs that sum to 4 only after wrapping a u64.
        r#"{"counts": [18446744073709551615, 5], "size": [2, 2]}"#,
        // A compressed count longer than 64 bits.
        r#"{"counts": "ooooooooooooo0", "size": [2, 2]}"#,
    ];
    for seg in cases {
        let p = write(dir.path(), "dets.json", det(seg).as_bytes());
        let e = x0_bop::detections::read_detections(&p).expect_err(seg);
        names_file(&e, &p);
    }
}

#[test]
fn mutated_files_get_errors_that_name_them_and_never_a_panic() {
    let dir = tmp();
    let d = dir.path();
    let mut report = Vec::new();

    // PLY, binary and ASCII.
    let ply_seed = |format: x0_bop::ply::Format| {
        let mut v = x0_bop::ply::Element::new("vertex", 3);
        v.push_scalar(
            "x",
            x0_bop::ply::ScalarType::F32,
            x0_bop::ply::Column::F32(vec![0.0, 1.5, -2.25]),
        );
        let mut f = x0_bop::ply::Element::new("face", 1);
        f.push_list(
            "vertex_indices",
            x0_bop::ply::ScalarType::U8,
            x0_bop::ply::ScalarType::I32,
            &[&[0.0, 1.0, 2.0]],
        );
        Ply {
            format,
            comments: vec![],
            elements: vec![v, f],
        }
        .to_bytes()
    };
    for (name, format) in [
        ("bin.ply", x0_bop::ply::Format::BinaryLittleEndian),
        ("ascii.ply", x0_bop::ply::Format::Ascii),
    ] {
        let r = fuzz(d, name, &ply_seed(format), budget(), |p| {
            Ply::read(p).map(|_| ())
        });
        report.push((name, r));
    }

    // PNG: RGB, 16-bit depth, mask; each seed written by the writer its reader pairs with.
    let seed = d.join("seed.png");
    let png_bytes = |write: &dyn Fn(&Path) -> x0_bop::Result<()>| {
        write(&seed).unwrap();
        std::fs::read(&seed).unwrap()
    };
    let rgb = png_bytes(&|p| {
        RgbImage {
            width: 5,
            height: 4,
            data: (0..60).map(|i| (i * 7) as u8).collect(),
        }
        .write_png(p)
    });
    let depth = png_bytes(&|p| {
        Gray16Image {
            width: 4,
            height: 3,
            data: (0..12).map(|i| i * 5000).collect(),
        }
        .write_png(p)
    });
    let mask = png_bytes(&|p| {
        Mask {
            width: 3,
            height: 2,
            data: vec![true, false, false, true, true, true],
        }
        .write_png(p)
    });
    let readers: [(&str, &[u8], Reader); 3] = [
        ("rgb.png", &rgb, |p| RgbImage::read_png(p).map(|_| ())),
        ("depth.png", &depth, |p| {
            Gray16Image::read_png(p).map(|_| ())
        }),
        ("mask.png", &mask, |p| Mask::read_png(p).map(|_| ())),
    ];
    for (name, bytes, read) in readers {
        report.push((name, fuzz(d, name, bytes, budget(), read)));
    }

    // Detections with both RLE forms.
    let dets = br#"[{"scene_id": 1, "image_id": 0, "category_id": 1, "score": 0.9, "bbox": [0, 0, 3, 2], "segmentation": {"counts": [1, 2, 3], "size": [2, 3]}, "time": 0.5},
 {"scene_id": 1, "image_id": 0, "category_id": 2, "score": 0.5, "bbox": [0, 0, 3, 2], "segmentation": {"counts": "121", "size": [2, 2]}, "time": 0.5}]"#;
    let r = fuzz(d, "dets.json", dets, budget(), |p| {
        x0_bop::detections::read_detections(p).map(|_| ())
    });
    report.push(("dets.json", r));

    // The dataset's JSON files.
    let json: [(&str, &[u8], Reader); 6] = [
        (
            "scene_gt.json",
            br#"{"0": [{"cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 1], "cam_t_m2c": [0, 0, 500], "obj_id": 1}]}"#,
            |p| x0_bop::scene::read_scene_gt(p).map(|_| ()),
        ),
        (
            "scene_gt_info.json",
            br#"{"0": [{"bbox_obj": [1, 2, 30, 40], "bbox_visib": [1, 2, 30, 40], "px_count_all": 900, "px_count_valid": 900, "px_count_visib": 800, "visib_fract": 0.89}]}"#,
            |p| x0_bop::scene::read_scene_gt_info(p).map(|_| ()),
        ),
        (
            "scene_camera.json",
            br#"{"0": {"cam_K": [600, 0, 320, 0, 600, 240, 0, 0, 1], "depth_scale": 1.0}}"#,
            |p| x0_bop::scene::read_scene_camera(p).map(|_| ()),
        ),
        (
            "models_info.json",
            br#"{"1": {"diameter": 160.9, "min_x": -75, "min_y": -25, "min_z": -15, "size_x": 150, "size_y": 50, "size_z": 30, "symmetries_discrete": [[-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]]}}"#,
            |p| x0_bop::models::read_models_info(p).map(|_| ()),
        ),
        (
            "test_targets_bop19.json",
            br#"[{"im_id": 0, "inst_count": 1, "obj_id": 1, "scene_id": 1}]"#,
            |p| x0_bop::scene::read_targets_bop19(p).map(|_| ()),
        ),
        (
            "test_targets_bop24.json",
            br#"[{"im_id": 0, "scene_id": 1}]"#,
            |p| x0_bop::scene::read_targets_bop24(p).map(|_| ()),
        ),
    ];
    for (name, bytes, read) in json {
        report.push((name, fuzz(d, name, bytes, budget(), read)));
    }

    // Results CSV.
    let csv = b"scene_id,im_id,obj_id,score,R,t,time\n1,0,1,0.9,1 0 0 0 1 0 0 0 1,0 0 500,0.5\n1,1,2,0.8,1 0 0 0 1 0 0 0 1,10 0 600,0.5\n";
    let r = fuzz(d, "results.csv", csv, budget(), |p| {
        x0_bop::results::read_results(p).map(|_| ())
    });
    report.push(("results.csv", r));

    for (name, (tried, refused)) in &report {
        eprintln!(
            "{name}: {tried} mutated inputs, {refused} refused with an error naming the file"
        );
        // The loop must exercise the error paths, not only inputs that still parse.
        assert!(
            *refused * 4 >= *tried,
            "{name}: only {refused} of {tried} refused"
        );
    }
}
