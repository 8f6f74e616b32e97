//! Lossless per-frame PNG compression of u8 image-like tensors: `(T, H, W, C)` with C = 1, 3 or 4,
//! or `(T, H, W)` (masks, label maps). Episode files store camera frames this way
//! (`data::episodes`, format v2); any other per-frame u8 tensor (segmentation masks) can use the
//! same two functions.
//!
//! A tensor becomes the concatenation of T PNG streams plus `T + 1` offsets into it, so frame t is
//! `bytes[offsets[t]..offsets[t + 1]]` and can be decoded alone. PNG rather than a video codec:
//! lossless (a policy trained on the imported frames sees exactly the simulator's pixels), and
//! the `png` crate is already a dependency.

#[derive(Debug, thiserror::Error)]
pub enum FramesError {
    #[error("frames of shape {shape:?}: {message}")]
    Shape { shape: Vec<usize>, message: String },
    #[error("frame {index}: PNG {message}")]
    Png { index: usize, message: String },
}

/// T frames, PNG-encoded back to back.
#[derive(Debug, Clone, PartialEq)]
pub struct EncodedFrames {
    pub bytes: Vec<u8>,
    /// `T + 1` offsets into `bytes`, starting at 0.
    pub offsets: Vec<i64>,
}

/// (T, H, W, C, colour type) of a frames shape.
fn layout(shape: &[usize]) -> Result<(usize, usize, usize, usize, png::ColorType), FramesError> {
    let bad = |message: &str| FramesError::Shape {
        shape: shape.to_vec(),
        message: message.into(),
    };
    let (t, h, w, c) = match *shape {
        [t, h, w] => (t, h, w, 1),
        [t, h, w, c] => (t, h, w, c),
        _ => return Err(bad("expected (T, H, W) or (T, H, W, C)")),
    };
    let color = match c {
        1 => png::ColorType::Grayscale,
        3 => png::ColorType::Rgb,
        4 => png::ColorType::Rgba,
        _ => return Err(bad("channels must be 1, 3 or 4")),
    };
    if h == 0 || w == 0 || u32::try_from(h.max(w)).is_err() {
        return Err(bad("empty or oversized frames"));
    }
    Ok((t, h, w, c, color))
}

/// Encode `data` (row-major, `shape`) frame by frame.
pub fn encode(data: &[u8], shape: &[usize]) -> Result<EncodedFrames, FramesError> {
    let (t, h, w, c, color) = layout(shape)?;
    let frame = h * w * c;
    if data.len() != t * frame {
        return Err(FramesError::Shape {
            shape: shape.to_vec(),
            message: format!("{} bytes of data", data.len()),
        });
    }
    let mut bytes = Vec::with_capacity(data.len() / 4);
    let mut offsets = Vec::with_capacity(t + 1);
    offsets.push(0);
    for (index, pixels) in data.chunks_exact(frame.max(1)).take(t).enumerate() {
        let png_err = |e: png::EncodingError| FramesError::Png {
            index,
            message: e.to_string(),
        };
        let mut enc = png::Encoder::new(&mut bytes, w as u32, h as u32);
        enc.set_color(color);
        enc.set_depth(png::BitDepth::Eight);
        // Fast: within a few percent of Balanced on rendered frames at a fraction of the time
        // (a 600-step LIBERO episode has 1,200 frames to encode).
        enc.set_compression(png::Compression::Fast);
        let mut writer = enc.write_header().map_err(png_err)?;
        writer.write_image_data(pixels).map_err(png_err)?;
        writer.finish().map_err(png_err)?;
        offsets.push(bytes.len() as i64);
    }
    Ok(EncodedFrames { bytes, offsets })
}

/// Decode frames written by [`encode`] back into `shape`'s row-major bytes; every frame must have
/// the size and colour type `shape` says.
pub fn decode(bytes: &[u8], offsets: &[i64], shape: &[usize]) -> Result<Vec<u8>, FramesError> {
    let (t, h, w, c, color) = layout(shape)?;
    let frame = h * w * c;
    if offsets.len() != t + 1 {
        return Err(FramesError::Shape {
            shape: shape.to_vec(),
            message: format!("{} offsets, expected {}", offsets.len(), t + 1),
        });
    }
    let mut out = vec![0u8; t * frame];
    for index in 0..t {
        let png_err = |message: String| FramesError::Png { index, message };
        let (a, b) = (offsets[index], offsets[index + 1]);
        if a < 0 || b < a || b as usize > bytes.len() {
            return Err(png_err(format!(
                "offsets {a}..{b} outside {} bytes",
                bytes.len()
            )));
        }
        let mut dec = png::Decoder::new(std::io::Cursor::new(&bytes[a as usize..b as usize]));
        dec.set_transformations(png::Transformations::IDENTITY);
        let mut reader = dec.read_info().map_err(|e| png_err(e.to_string()))?;
        let info = reader.info();
        let (ww, hh) = (info.width as usize, info.height as usize);
        if (hh, ww) != (h, w) || info.color_type != color || info.bit_depth != png::BitDepth::Eight
        {
            return Err(png_err(format!(
                "is {hh}x{ww} {:?} {:?}, expected {:?}",
                info.color_type, info.bit_depth, shape
            )));
        }
        let dst = &mut out[index * frame..(index + 1) * frame];
        reader.next_frame(dst).map_err(|e| png_err(e.to_string()))?;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_round_trip_exactly_and_reject_wrong_shapes() {
        for shape in [
            vec![3usize, 5, 7, 3],
            vec![2, 4, 6],
            vec![1, 3, 3, 4],
            vec![0, 4, 4, 3],
        ] {
            let n: usize = shape.iter().product();
            let data: Vec<u8> = (0..n).map(|i| (i * 37 % 251) as u8).collect();
            let enc = encode(&data, &shape).unwrap();
            assert_eq!(enc.offsets.len(), shape[0] + 1);
            assert_eq!(decode(&enc.bytes, &enc.offsets, &shape).unwrap(), data);
        }
        let data = vec![0u8; 2 * 64 * 64 * 3];
        let enc = encode(&data, &[2, 64, 64, 3]).unwrap();
        // Flat frames compress to a small fraction of their 12 KB.
        assert!(enc.bytes.len() < data.len() / 20, "{}", enc.bytes.len());
        assert!(decode(&enc.bytes, &enc.offsets, &[2, 64, 65, 3]).is_err());
        assert!(decode(&enc.bytes, &enc.offsets, &[2, 64, 64]).is_err());
        assert!(decode(&enc.bytes, &enc.offsets[..2], &[2, 64, 64, 3]).is_err());
        assert!(encode(&data, &[2, 64, 64, 2]).is_err());
        assert!(encode(&data[1..], &[2, 64, 64, 3]).is_err());
    }
}
