use std::path::Path;

/// What can go wrong loading DINOv2 weights or describing images with them. Every file error
/// names the file, and where a tensor is at fault, its key.
#[derive(Debug, thiserror::Error)]
pub enum DinoError {
    #[error("{path}: cannot read the weights: {message}")]
    Open { path: String, message: String },
    #[error(
        "{path}: not a DINOv2 weight file (neither the official key `patch_embed.proj.weight` \
         nor the Hugging Face key `embeddings.patch_embeddings.projection.weight` is in it; \
         it has {count} tensors{sample})"
    )]
    Layout {
        path: String,
        count: usize,
        sample: String,
    },
    #[error("{path}: tensor `{key}` is missing ({why})")]
    Missing {
        path: String,
        key: String,
        why: String,
    },
    #[error("{path}: tensor `{key}` has shape {found:?}, expected {expected}")]
    Shape {
        path: String,
        key: String,
        found: Vec<usize>,
        expected: String,
    },
    #[error("{path}: tensor `{key}`: {message}")]
    Data {
        path: String,
        key: String,
        message: String,
    },
    #[error("{path}: {message}")]
    Config { path: String, message: String },
    #[error("input: {0}")]
    Input(String),
}

pub(crate) fn path_str(path: &Path) -> String {
    path.display().to_string()
}
