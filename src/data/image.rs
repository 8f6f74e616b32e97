//! Image files: PNG and JPEG through the `image` crate, as 8-bit RGB; BGR buffers (OpenCV-written
//! datasets) turned around.

use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum ImageError {
    #[error("{path}: {message}")]
    Decode { path: PathBuf, message: String },
    #[error("{path}: no .png, .jpg or .jpeg images in this folder")]
    EmptyFolder { path: PathBuf },
}

/// An 8-bit RGB image, row-major `(H, W, 3)`.
#[derive(Debug, Clone, PartialEq)]
pub struct RgbImage {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>,
}

impl RgbImage {
    /// From a BGR buffer (e.g. arrays written by OpenCV): swaps the channels.
    pub fn from_bgr(height: usize, width: usize, mut data: Vec<u8>) -> Self {
        for px in data.chunks_exact_mut(3) {
            px.swap(0, 2);
        }
        Self {
            width,
            height,
            data,
        }
    }
}

/// Decode a PNG or JPEG file to RGB (alpha dropped, grey expanded). The format is read from the
/// file's first bytes, not its extension: datasets hold PNGs named `.jpg`.
pub fn load(path: &Path) -> Result<RgbImage, ImageError> {
    let err = |message: String| ImageError::Decode {
        path: path.to_path_buf(),
        message,
    };
    let img = image::ImageReader::open(path)
        .map_err(|e| err(e.to_string()))?
        .with_guessed_format()
        .map_err(|e| err(e.to_string()))?
        .decode()
        .map_err(|e| err(e.to_string()))?;
    let rgb = img.to_rgb8();
    Ok(RgbImage {
        width: rgb.width() as usize,
        height: rgb.height() as usize,
        data: rgb.into_raw(),
    })
}

/// Save RGB as PNG (atomically).
pub fn save_png(path: &Path, img: &RgbImage) -> Result<(), ImageError> {
    let buf = image::RgbImage::from_raw(img.width as u32, img.height as u32, img.data.clone())
        .ok_or_else(|| ImageError::Decode {
            path: path.to_path_buf(),
            message: "buffer size".into(),
        })?;
    let mut bytes = Vec::new();
    buf.write_to(
        &mut std::io::Cursor::new(&mut bytes),
        image::ImageFormat::Png,
    )
    .map_err(|e| ImageError::Decode {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    crate::util::fs::atomic_write(path, &bytes).map_err(|e| ImageError::Decode {
        path: path.to_path_buf(),
        message: e.to_string(),
    })
}

fn is_image(p: &Path) -> bool {
    matches!(
        p.extension()
            .and_then(|e| e.to_str())
            .map(|e| e.to_ascii_lowercase())
            .as_deref(),
        Some("png" | "jpg" | "jpeg")
    )
}

/// The image files of a folder, sorted by name; or the file itself.
pub fn list_images(path: &Path) -> Result<Vec<PathBuf>, ImageError> {
    if path.is_file() {
        return Ok(vec![path.to_path_buf()]);
    }
    let entries = std::fs::read_dir(path).map_err(|e| ImageError::Decode {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    let mut files: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file() && is_image(p))
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(ImageError::EmptyFolder {
            path: path.to_path_buf(),
        });
    }
    Ok(files)
}
