//! COCO3D annotations drawn over a photo, bytes in and PNG bytes out: what `la3d render`
//! writes and what the coordinator's dashboard shows.

use la3d_formats::coco3d::{corners_of, Annotation};
use la3d_geometry::PinholeCamera;
use thiserror::Error;

use crate::canvas::Canvas;
use crate::{draw_boxes, DrawBox};

#[derive(Debug, Error)]
pub enum OverlayError {
    #[error("cannot decode the image: {0}")]
    Decode(String),
    #[error("cannot encode the picture: {0}")]
    Encode(String),
    #[error("the camera does not fit the image: {0}")]
    Camera(String),
}

/// The box's quality score: `score`, else the diagnostics' score.
pub fn box_score(a: &Annotation) -> Option<f64> {
    a.score.or_else(|| {
        a.diagnostics
            .as_ref()
            .and_then(|d| d.get("score"))
            .and_then(|s| s.as_f64())
    })
}

/// The label drawn beside a box: its category and score.
pub fn box_label(a: &Annotation) -> String {
    match box_score(a) {
        Some(s) => format!("{} {s:.2}", a.category_name),
        None => a.category_name.clone(),
    }
}

pub fn draw_box(a: &Annotation) -> DrawBox {
    DrawBox {
        corners: corners_of(&a.bbox3D_cam),
        category_id: a.category_id,
        label: box_label(a),
    }
}

/// A photo (JPEG, PNG) as a canvas.
pub fn canvas_from_image(bytes: &[u8]) -> Result<Canvas, OverlayError> {
    let picture = image::load_from_memory(bytes)
        .map_err(|e| OverlayError::Decode(e.to_string()))?
        .to_rgb8();
    let pixels = picture
        .as_raw()
        .chunks_exact(3)
        .map(|c| [c[0], c[1], c[2]])
        .collect();
    Canvas::from_pixels(picture.width(), picture.height(), pixels)
        .ok_or_else(|| OverlayError::Decode("pixel buffer of the wrong size".into()))
}

pub fn png_from_canvas(canvas: &Canvas) -> Result<Vec<u8>, OverlayError> {
    let flat: Vec<u8> = canvas.pixels.iter().flatten().copied().collect();
    let img = image::RgbImage::from_raw(canvas.width, canvas.height, flat)
        .ok_or_else(|| OverlayError::Encode("canvas of the wrong size".into()))?;
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png)
        .map_err(|e| OverlayError::Encode(e.to_string()))?;
    Ok(out.into_inner())
}

/// The photo with the annotations' boxes drawn over it, as PNG bytes. `k` is the image's
/// intrinsics matrix in pixels.
pub fn overlay_png(
    photo: &[u8],
    k: [[f64; 3]; 3],
    annotations: &[Annotation],
) -> Result<Vec<u8>, OverlayError> {
    let mut canvas = canvas_from_image(photo)?;
    let camera = PinholeCamera::from_k(k, canvas.width, canvas.height)
        .map_err(|e| OverlayError::Camera(e.to_string()))?;
    let boxes: Vec<DrawBox> = annotations.iter().map(draw_box).collect();
    draw_boxes(&mut canvas, &camera, &boxes);
    png_from_canvas(&canvas)
}
