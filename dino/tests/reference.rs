//! The ViT against PyTorch: the fixture (`bench/dino/make_fixture.py`) holds two small
//! random-initialised DINOv2 models in both key layouts and the tokens `transformers` gave for
//! fixed inputs; every layout, input and layer must match within 1e-4 of the reference's
//! largest value, on the CPU backend and (feature `wgpu`) on Vulkan.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use burn_store::{ModuleStore, SafetensorsStore};
use burn_tensor::backend::Backend;
use x0_dino::{Cpu, DinoError, Layout, PosInterp, Variant, Vit, image, weights};

fn fixture(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(rel)
}

/// Input k of `shape`: sin(0.013 (k + 1) i + k) · 2 at flat index i (the script's rule).
fn input(k: usize, shape: [usize; 4]) -> Vec<f32> {
    let n: usize = shape.iter().product();
    (0..n)
        .map(|i| ((0.013 * (k + 1) as f64 * i as f64 + k as f64).sin() * 2.0) as f32)
        .collect()
}

const INPUTS: [(&str, [usize; 4]); 3] = [
    ("native", [2, 3, 56, 56]),
    ("wide", [1, 3, 42, 70]),
    ("large", [1, 3, 84, 84]),
];

struct Reference(BTreeMap<String, (Vec<usize>, Vec<f32>)>);

impl Reference {
    fn load() -> Self {
        let mut store = SafetensorsStore::from_file(fixture("reference.safetensors"));
        let all = store.get_all_snapshots().expect("reference.safetensors");
        Reference(
            all.iter()
                .map(|(k, s)| {
                    let data = s.to_data().unwrap().convert::<f32>();
                    (k.clone(), (s.shape.to_vec(), data.to_vec::<f32>().unwrap()))
                })
                .collect(),
        )
    }

    fn get(&self, key: &str) -> &(Vec<usize>, Vec<f32>) {
        self.0
            .get(key)
            .unwrap_or_else(|| panic!("reference has no {key}"))
    }
}

fn assert_close(what: &str, got: &[f32], shape: &[usize], want: &(Vec<usize>, Vec<f32>)) {
    assert_eq!(shape, want.0.as_slice(), "{what}: shape");
    let scale = want.1.iter().fold(0f32, |m, v| m.max(v.abs()));
    let worst = got
        .iter()
        .zip(&want.1)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(
        worst <= 1e-4 * scale,
        "{what}: largest difference {worst:e}, reference scale {scale}"
    );
}

/// Every input and both layers of the model at `rel` against the references under `tag`.
fn check_model<B: Backend>(rel: &str, tag: &str, device: &B::Device) {
    let w = weights::read(&fixture(rel)).unwrap();
    let vit = Vit::<B>::load(w, device).unwrap();
    let reference = Reference::load();
    for (k, (name, shape)) in INPUTS.iter().enumerate() {
        let [n, _, h, wd] = *shape;
        // The script's inputs are already planes; the test feeds them as such.
        let x = burn_tensor::Tensor::<B, 4>::from_data(
            burn_tensor::TensorData::new(input(k, *shape), *shape),
            device,
        );
        for (layer, layers) in [("last", None), ("1", Some(1))] {
            let t = vit.forward(x.clone(), layers).unwrap();
            assert_eq!((t.rows, t.cols), (h / 14, wd / 14));
            let what = format!("{rel} {name} layer {layer}");
            let cls = t.cls.into_data().convert::<f32>().to_vec::<f32>().unwrap();
            let d = vit.config.dim;
            assert_close(
                &format!("{what} cls"),
                &cls,
                &[n, d],
                reference.get(&format!("{tag}.{name}.{layer}.cls")),
            );
            let patches = t
                .patches
                .into_data()
                .convert::<f32>()
                .to_vec::<f32>()
                .unwrap();
            assert_close(
                &format!("{what} patches"),
                &patches,
                &[n, t.rows * t.cols, d],
                reference.get(&format!("{tag}.{name}.{layer}.patches")),
            );
        }
    }
}

fn check_all<B: Backend>(device: &B::Device) {
    check_model::<B>("tiny/hf/model.safetensors", "tiny.hf", device);
    check_model::<B>("tiny/official/model.pth", "tiny.official", device);
    check_model::<B>("tiny-reg/hf/model.safetensors", "tiny-reg", device);
    check_model::<B>("tiny-reg/official/model.pth", "tiny-reg", device);
}

#[test]
fn tokens_match_pytorch_on_the_cpu_backend() {
    check_all::<Cpu>(&Default::default());
}

#[cfg(feature = "wgpu")]
#[test]
fn tokens_match_pytorch_on_vulkan() {
    check_all::<x0_dino::Vulkan>(&Default::default());
}

#[test]
fn the_shape_is_inferred_from_the_tensors() {
    let w = weights::read(&fixture("tiny/official/model.pth")).unwrap();
    assert_eq!(w.layout, Layout::Official);
    let c = &w.config;
    assert_eq!(
        (
            c.variant,
            c.dim,
            c.depth,
            c.heads,
            c.ffn_hidden,
            c.registers,
            c.pos_grid
        ),
        (Variant::Custom, 32, 2, 2, 128, 0, 4)
    );
    assert_eq!(c.interp, PosInterp::OffsetScale);
    assert_eq!(w.sha256.len(), 64);

    let w = weights::read(&fixture("tiny-reg/hf/model.safetensors")).unwrap();
    assert_eq!(w.layout, Layout::HuggingFace);
    let c = &w.config;
    assert_eq!(c.ffn, x0_dino::Ffn::SwiGlu);
    // (int(16 · 4 · 2/3) + 7) // 8 · 8, as both sources size SwiGLU.
    assert_eq!(
        (c.dim, c.depth, c.heads, c.ffn_hidden, c.registers),
        (16, 1, 2, 48, 4)
    );
    assert_eq!(c.interp, PosInterp::SizeAntialias);
    assert_eq!(c.name(), "dinov2-custom-reg");
}

#[test]
fn crops_are_normalised_channel_first() {
    let rgb = [0.485f32, 0.456, 0.406, 1.0, 1.0, 1.0];
    let t = image::batch::<Cpu>(&rgb, 1, 1, 2, &Default::default()).unwrap();
    let v = t.into_data().to_vec::<f32>().unwrap();
    let want = [
        0.0,
        (1.0 - 0.485) / 0.229,
        0.0,
        (1.0 - 0.456) / 0.224,
        0.0,
        (1.0 - 0.406) / 0.225,
    ];
    for (a, b) in v.iter().zip(want) {
        assert!((a - b).abs() < 1e-5, "{v:?}");
    }
    assert!(matches!(
        image::batch::<Cpu>(&rgb, 2, 1, 2, &Default::default()),
        Err(DinoError::Input(_))
    ));
}

#[test]
fn a_bad_input_size_or_layer_is_an_error() {
    let w = weights::read(&fixture("tiny/hf/model.safetensors")).unwrap();
    let dev = Default::default();
    let vit = Vit::<Cpu>::load(w, &dev).unwrap();
    let x = |h: usize, w: usize| burn_tensor::Tensor::<Cpu, 4>::zeros([1, 3, h, w], &dev);
    let e = vit.forward(x(50, 56), None).err().unwrap();
    assert!(e.to_string().contains("multiple of 14"), "{e}");
    let e = vit.forward(x(56, 56), Some(3)).err().unwrap();
    assert!(e.to_string().contains("blocks 1 to 2"), "{e}");
    assert!(vit.forward(x(56, 56), Some(0)).is_err());
}

#[test]
fn random_weights_have_the_released_shapes() {
    let w = x0_dino::Weights::random(Variant::Small, false).unwrap();
    let c = w.config.clone();
    assert_eq!(
        (c.dim, c.depth, c.heads, c.ffn_hidden, c.pos_grid),
        (384, 12, 6, 1536, 37)
    );
    assert_eq!(c.name(), "dinov2-vits14");
    let dev = Default::default();
    let vit = Vit::<Cpu>::load(w, &dev).unwrap();
    let x = burn_tensor::Tensor::<Cpu, 4>::zeros([1, 3, 42, 28], &dev);
    let t = vit.forward(x, Some(2)).unwrap();
    assert_eq!(t.patches.dims(), [1, 6, 384]);
    let g = x0_dino::Weights::random(Variant::Giant, true)
        .unwrap()
        .config;
    assert_eq!(
        (g.ffn_hidden, g.registers, g.ffn),
        (4096, 4, x0_dino::Ffn::SwiGlu)
    );
    assert!(x0_dino::Weights::random(Variant::Custom, false).is_none());
}
