//! Image loading with errors that name the file.

use super::SourceError;
use image::RgbImage;
use std::path::Path;

/// Loads a PNG or JPEG as 8-bit RGB.
pub fn load_rgb(path: &Path) -> Result<RgbImage, SourceError> {
    let reader = image::ImageReader::open(path)
        .map_err(|e| SourceError::io(path, &e))?
        .with_guessed_format()
        .map_err(|e| SourceError::io(path, &e))?;
    let img = reader.decode().map_err(|e| SourceError::Image { path: path.to_path_buf(), detail: e.to_string() })?;
    Ok(img.to_rgb8())
}
