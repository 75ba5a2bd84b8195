//! Crops to the network's input: RGB in 0..1, interleaved, to ImageNet-normalised planes.

use burn_tensor::backend::Backend;
use burn_tensor::{Tensor, TensorData};

use crate::error::DinoError;

/// The ImageNet statistics every DINOv2 release was trained with.
pub const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
pub const STD: [f32; 3] = [0.229, 0.224, 0.225];

/// A batch of `n` crops of `height × width` (interleaved RGB in 0..1, one after another) as a
/// `[n, 3, height, width]` tensor on `device`.
pub fn batch<B: Backend>(
    rgb: &[f32],
    n: usize,
    height: usize,
    width: usize,
    device: &B::Device,
) -> Result<Tensor<B, 4>, DinoError> {
    let plane = height * width;
    if rgb.len() != n * plane * 3 {
        return Err(DinoError::Input(format!(
            "{} values for {n} crops of {height} × {width} × 3",
            rgb.len()
        )));
    }
    let mut planes = vec![0f32; rgb.len()];
    for (i, px) in rgb.chunks_exact(3).enumerate() {
        let (img, p) = (i / plane, i % plane);
        for c in 0..3 {
            planes[(img * 3 + c) * plane + p] = (px[c] - MEAN[c]) / STD[c];
        }
    }
    Ok(Tensor::from_data(
        TensorData::new(planes, [n, 3, height, width]),
        device,
    ))
}
