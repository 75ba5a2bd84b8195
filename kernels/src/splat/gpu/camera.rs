//! The camera block: the per-view uniforms every splat kernel reads, one `f32` array whose
//! layout is named here once, for the host ([`crate::splat::pipeline::camera_block`] writes it)
//! and the kernels (which read it by these names, never by bare offsets).

/// Focal lengths and principal point (pixels).
pub const CAM_FX: usize = 0;
pub const CAM_FY: usize = 1;
pub const CAM_CX: usize = 2;
pub const CAM_CY: usize = 3;
/// Image size (pixels).
pub const CAM_WIDTH: usize = 4;
pub const CAM_HEIGHT: usize = 5;
/// Depth range (mm).
pub const CAM_NEAR: usize = 6;
pub const CAM_FAR: usize = 7;
/// R of the object-to-camera pose, 9 floats row-major.
pub const CAM_R: usize = 8;
/// t of the pose, 3 floats (mm).
pub const CAM_T: usize = 17;
/// The camera centre in the object frame (−Rᵀt), 3 floats.
pub const CAM_CENTRE: usize = 20;
/// The projection's clamp limits on x/z and y/z: x min, x max, y min, y max.
pub const CAM_CLAMP: usize = 23;
/// The background colour, 3 floats.
pub const CAM_BACKGROUND: usize = 27;
/// Floats in the camera block.
pub const CAM: usize = 30;
