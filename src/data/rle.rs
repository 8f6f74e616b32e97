//! COCO segmentations as pycocotools decodes them: polygon rasterisation, uncompressed RLE counts and
//! the compressed (LEB128-like) RLE string, all over **column-major** pixels starting with a run of
//! zeros.
//!
//! Each function mirrors one routine of pycocotools' `common/maskApi.c` (`rleFrPoly`, `rleFrBbox`,
//! `rleEncode`, `rleDecode`, `rleToString`, `rleFrString`) and `coco.py::annToRLE` for how a
//! segmentation list is read, including its quirks: a first polygon of exactly four numbers makes the
//! whole list bounding boxes, and the string delta coding starts at the third count (`m > 2`), so
//! that files written by pycocotools decode bit for bit. Masks handed in and out of this module are
//! row-major `H × W` u8 with values 0/1.

/// A run-length encoded binary mask: `counts` alternate zeros and ones over column-major pixels,
/// starting with zeros (a mask that starts with a one has a leading count of 0).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Rle {
    pub height: usize,
    pub width: usize,
    pub counts: Vec<u32>,
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum RleError {
    #[error("RLE counts sum to {sum} but the mask has {height}x{width} = {} pixels", height * width)]
    CountMismatch {
        sum: u64,
        height: usize,
        width: usize,
    },
    #[error("compressed RLE string: character {ch:?} at {pos} is outside '0'..='o'")]
    BadChar { ch: char, pos: usize },
    #[error("compressed RLE string: count {index} is negative or too long")]
    BadCount { index: usize },
    #[error("polygon list mixes bounding boxes and polygons (first entry has 4 numbers, entry {index} has {len})")]
    MixedBoxes { index: usize, len: usize },
}

/// pycocotools `rleDecode` into a row-major mask. Unlike pycocotools (which leaves pixels
/// uninitialised when the counts fall short and overruns the buffer when they exceed), counts that do
/// not sum to `H·W` are an error: such a file is corrupt and its masks meaningless.
pub fn decode(rle: &Rle) -> Result<Vec<u8>, RleError> {
    let (h, w) = (rle.height, rle.width);
    let sum: u64 = rle.counts.iter().map(|&c| c as u64).sum();
    if sum != (h * w) as u64 {
        return Err(RleError::CountMismatch {
            sum,
            height: h,
            width: w,
        });
    }
    let mut out = vec![0u8; h * w];
    let mut pos = 0usize;
    for (j, &c) in rle.counts.iter().enumerate() {
        let c = c as usize;
        if j % 2 == 1 {
            // Column-major index i is pixel (y = i % h, x = i / h).
            for i in pos..pos + c {
                out[(i % h) * w + i / h] = 1;
            }
        }
        pos += c;
    }
    Ok(out)
}

/// pycocotools `rleEncode` of a row-major mask (any non-zero value counts as foreground).
pub fn encode(height: usize, width: usize, mask: &[u8]) -> Rle {
    assert_eq!(
        mask.len(),
        height * width,
        "mask buffer is not {height}x{width}"
    );
    let mut counts = Vec::new();
    let mut prev = false;
    let mut run = 0u32;
    for x in 0..width {
        for y in 0..height {
            let v = mask[y * width + x] != 0;
            if v != prev {
                counts.push(run);
                run = 0;
                prev = v;
            }
            run += 1;
        }
    }
    counts.push(run);
    Rle {
        height,
        width,
        counts,
    }
}

/// pycocotools `rleToString`: counts from the third on are stored as differences to the count two
/// places earlier, each value in 5-bit groups with a continuation bit, offset by '0'.
pub fn counts_to_string(counts: &[u32]) -> String {
    let mut s = String::new();
    for (i, &c) in counts.iter().enumerate() {
        let mut x = c as i64;
        if i > 2 {
            x -= counts[i - 2] as i64;
        }
        loop {
            let mut c = (x & 0x1f) as u8;
            x >>= 5;
            let more = if c & 0x10 != 0 { x != -1 } else { x != 0 };
            if more {
                c |= 0x20;
            }
            s.push((c + 48) as char);
            if !more {
                break;
            }
        }
    }
    s
}

/// pycocotools `rleFrString`, the inverse of [`counts_to_string`].
pub fn counts_from_string(s: &str) -> Result<Vec<u32>, RleError> {
    let bytes = s.as_bytes();
    let mut counts: Vec<u32> = Vec::new();
    let mut p = 0usize;
    while p < bytes.len() {
        let mut x: i64 = 0;
        let mut k = 0u32;
        loop {
            let Some(&b) = bytes.get(p) else {
                // The last group still had its continuation bit set.
                return Err(RleError::BadCount {
                    index: counts.len(),
                });
            };
            if !(48..48 + 64).contains(&b) {
                return Err(RleError::BadChar {
                    ch: b as char,
                    pos: p,
                });
            }
            // A u32 count needs at most 7 groups of 5 bits; more means a corrupt string.
            if k >= 7 {
                return Err(RleError::BadCount {
                    index: counts.len(),
                });
            }
            let c = (b - 48) as i64;
            x |= (c & 0x1f) << (5 * k);
            p += 1;
            k += 1;
            if c & 0x20 == 0 {
                if c & 0x10 != 0 {
                    x |= -1i64 << (5 * k);
                }
                break;
            }
        }
        let m = counts.len();
        if m > 2 {
            x += counts[m - 2] as i64;
        }
        if !(0..=u32::MAX as i64).contains(&x) {
            return Err(RleError::BadCount { index: m });
        }
        counts.push(x as u32);
    }
    Ok(counts)
}

/// pycocotools `rleFrPoly`: the polygon `x0,y0,x1,y1,…` (pixel coordinates with pixel edges at
/// integers, so pixel `(x, y)` has its centre at `(x + 0.5, y + 0.5)`) rasterised by walking its
/// edges on a 5× upsampled grid and keeping the crossings of the column centres.
pub fn from_polygon(xy: &[f64], height: usize, width: usize) -> Rle {
    let k = xy.len() / 2;
    if k == 0 {
        return Rle {
            height,
            width,
            counts: vec![(height * width) as u32],
        };
    }
    let scale = 5.0f64;
    // C's `(int)(v + .5)` truncates toward zero, which `as i32` reproduces (also for negatives).
    let mut x: Vec<i32> = (0..k).map(|j| (scale * xy[2 * j] + 0.5) as i32).collect();
    let mut y: Vec<i32> = (0..k)
        .map(|j| (scale * xy[2 * j + 1] + 0.5) as i32)
        .collect();
    x.push(x[0]);
    y.push(y[0]);
    // Dense boundary points, edge by edge, stepping one unit along the longer axis.
    let mut u: Vec<i32> = Vec::new();
    let mut v: Vec<i32> = Vec::new();
    for j in 0..k {
        let (mut xs, mut xe, mut ys, mut ye) = (x[j], x[j + 1], y[j], y[j + 1]);
        let dx = (xe - xs).abs();
        let dy = (ys - ye).abs();
        let flip = (dx >= dy && xs > xe) || (dx < dy && ys > ye);
        if flip {
            std::mem::swap(&mut xs, &mut xe);
            std::mem::swap(&mut ys, &mut ye);
        }
        let s = if dx >= dy {
            (ye - ys) as f64 / dx as f64
        } else {
            (xe - xs) as f64 / dy as f64
        };
        if dx >= dy {
            for d in 0..=dx {
                let t = if flip { dx - d } else { d };
                u.push(t + xs);
                v.push((ys as f64 + s * t as f64 + 0.5) as i32);
            }
        } else {
            for d in 0..=dy {
                let t = if flip { dy - d } else { d };
                v.push(t + ys);
                u.push((xs as f64 + s * t as f64 + 0.5) as i32);
            }
        }
    }
    // Points where the boundary crosses a column centre, downsampled to pixel coordinates.
    let mut a: Vec<u32> = Vec::new();
    for j in 1..u.len() {
        if u[j] == u[j - 1] {
            continue;
        }
        let xd = if u[j] < u[j - 1] { u[j] } else { u[j] - 1 } as f64;
        let xd = (xd + 0.5) / scale - 0.5;
        if xd.floor() != xd || xd < 0.0 || xd > (width as f64 - 1.0) {
            continue;
        }
        let yd = if v[j] < v[j - 1] { v[j] } else { v[j - 1] } as f64;
        let mut yd = (yd + 0.5) / scale - 0.5;
        if yd < 0.0 {
            yd = 0.0;
        } else if yd > height as f64 {
            yd = height as f64;
        }
        let yd = yd.ceil();
        a.push((xd as i64 * height as i64 + yd as i64) as u32);
    }
    // The sorted crossing positions, as differences, are the run lengths; zero-length runs merge
    // their neighbours, exactly as the C code does.
    a.push((height * width) as u32);
    a.sort_unstable();
    let mut p = 0u32;
    for t in a.iter_mut() {
        let cur = *t;
        *t -= p;
        p = cur;
    }
    let mut b: Vec<u32> = vec![a[0]];
    let mut j = 1;
    while j < a.len() {
        if a[j] > 0 {
            b.push(a[j]);
            j += 1;
        } else {
            j += 1;
            if j < a.len() {
                *b.last_mut().expect("b starts non-empty") += a[j];
                j += 1;
            }
        }
    }
    Rle {
        height,
        width,
        counts: b,
    }
}

/// pycocotools `rleFrBbox`: the box `[x, y, w, h]` as the polygon of its corners.
pub fn from_bbox(bbox: [f64; 4], height: usize, width: usize) -> Rle {
    let [xs, ys, bw, bh] = bbox;
    let (xe, ye) = (xs + bw, ys + bh);
    from_polygon(&[xs, ys, xs, ye, xe, ye, xe, ys], height, width)
}

/// A COCO polygon segmentation (list of polygons) as `annToMask` decodes it: each entry through
/// `frPyObjects`, then their union (`merge`). A first entry of exactly four numbers makes
/// pycocotools read every entry as an `[x, y, w, h]` box, which is reproduced. An empty list, or a
/// first entry under four numbers (on both of which pycocotools raises), gives an empty mask rather
/// than failing the whole dataset.
pub fn polygons_to_mask(
    polys: &[Vec<f64>],
    height: usize,
    width: usize,
) -> Result<Vec<u8>, RleError> {
    let mut mask = vec![0u8; height * width];
    let boxes = polys.first().is_some_and(|p| p.len() == 4);
    for (index, p) in polys.iter().enumerate() {
        let rle = if boxes {
            let b: [f64; 4] = p.as_slice().try_into().map_err(|_| RleError::MixedBoxes {
                index,
                len: p.len(),
            })?;
            from_bbox(b, height, width)
        } else {
            from_polygon(p, height, width)
        };
        for (m, v) in mask.iter_mut().zip(decode(&rle)?) {
            *m |= v;
        }
    }
    Ok(mask)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn encode_is_column_major_starting_with_zeros() {
        // 2x3, row-major:
        //   1 0 1
        //   1 0 0
        // column-major pixels: 1 1 | 0 0 | 1 0 -> runs: 0 zeros, 2 ones, 2 zeros, 1 one, 1 zero.
        let mask = [1, 0, 1, 1, 0, 0];
        let rle = encode(2, 3, &mask);
        assert_eq!(rle.counts, vec![0, 2, 2, 1, 1]);
        assert_eq!(decode(&rle).unwrap(), mask.to_vec());
    }

    #[test]
    fn decode_rejects_counts_that_do_not_cover_the_mask() {
        let short = Rle {
            height: 2,
            width: 2,
            counts: vec![1, 2],
        };
        assert!(matches!(
            decode(&short),
            Err(RleError::CountMismatch { sum: 3, .. })
        ));
        let long = Rle {
            height: 2,
            width: 2,
            counts: vec![1, 2, 3],
        };
        assert!(decode(&long).is_err());
    }

    #[test]
    fn string_coding_matches_hand_computed_groups() {
        // 5 -> '5'; 40 = 0b01000 + 1<<5 -> groups [8 | 0x20, 1] -> '8'+0x20 = 'X', '1'.
        assert_eq!(counts_to_string(&[5]), "5");
        assert_eq!(counts_to_string(&[40]), "X1");
        // From the fourth count on (pycocotools' `i > 2`), a count is stored as the difference to
        // the count two places earlier: 0 - 1 = -1 -> low bits 0x1f, sign bit set, no continuation
        // -> '0' + 31 = 'O'. The third count (3) is still stored whole.
        assert_eq!(counts_to_string(&[5, 1, 3, 0]), "513O");
        assert_eq!(counts_from_string("513O").unwrap(), vec![5, 1, 3, 0]);
        assert_eq!(counts_from_string("X1").unwrap(), vec![40]);
    }

    #[test]
    fn string_coding_round_trips_large_and_decreasing_counts() {
        let counts = vec![0, 70000, 3, 12, 1, 250000, 250001, 2, 0, 9];
        let s = counts_to_string(&counts);
        assert_eq!(counts_from_string(&s).unwrap(), counts);
    }

    #[test]
    fn string_decoding_rejects_garbage() {
        assert!(matches!(
            counts_from_string("5 1"),
            Err(RleError::BadChar { ch: ' ', pos: 1 })
        ));
        // 'p' (0x40 above '0') is outside the 6-bit alphabet.
        assert!(counts_from_string("p").is_err());
        // A continuation bit on the last character: the count never ends.
        assert!(matches!(
            counts_from_string("X"),
            Err(RleError::BadCount { index: 0 })
        ));
    }

    #[test]
    fn axis_aligned_square_covers_the_pixels_between_its_corners() {
        // COCO corners lie on pixel edges: a square from (1,1) to (4,4) covers the 3x3 pixels whose
        // centres (1.5..3.5) lie inside it, i.e. rows and columns 1..=3 of a 6x6 image.
        let rle = from_polygon(&[1.0, 1.0, 1.0, 4.0, 4.0, 4.0, 4.0, 1.0], 6, 6);
        let m = decode(&rle).unwrap();
        for y in 0..6 {
            for x in 0..6 {
                let inside = (1..=3).contains(&x) && (1..=3).contains(&y);
                assert_eq!(m[y * 6 + x], inside as u8, "pixel ({y},{x})");
            }
        }
        // The box form of the same square is the same mask.
        assert_eq!(decode(&from_bbox([1.0, 1.0, 3.0, 3.0], 6, 6)).unwrap(), m);
    }

    #[test]
    fn polygons_outside_the_image_are_clipped() {
        let m = decode(&from_polygon(
            &[-3.0, -3.0, -3.0, 2.0, 2.0, 2.0, 2.0, -3.0],
            4,
            4,
        ))
        .unwrap();
        let area: u32 = m.iter().map(|&v| v as u32).sum();
        assert_eq!(area, 4, "{m:?}");
        assert_eq!(&m[..2], &[1, 1]);
    }

    #[test]
    fn a_first_entry_of_four_numbers_makes_the_list_boxes() {
        let m = polygons_to_mask(&[vec![0.0, 0.0, 2.0, 1.0]], 3, 3).unwrap();
        assert_eq!(m, vec![1, 1, 0, 0, 0, 0, 0, 0, 0]);
        let mixed = polygons_to_mask(&[vec![0.0, 0.0, 2.0, 1.0], vec![0.0; 8]], 3, 3);
        assert!(matches!(
            mixed,
            Err(RleError::MixedBoxes { index: 1, len: 8 })
        ));
        // Lists pycocotools rejects decode to nothing rather than failing the dataset.
        assert_eq!(polygons_to_mask(&[], 2, 2).unwrap(), vec![0; 4]);
        assert_eq!(
            polygons_to_mask(&[vec![1.0, 1.0]], 2, 2).unwrap(),
            vec![0; 4]
        );
    }

    #[test]
    fn several_polygons_are_united() {
        let a = vec![0.0, 0.0, 0.0, 2.0, 2.0, 2.0, 2.0, 0.0];
        let b = vec![2.0, 2.0, 2.0, 4.0, 4.0, 4.0, 4.0, 2.0];
        let m = polygons_to_mask(&[a, b], 4, 4).unwrap();
        let area: u32 = m.iter().map(|&v| v as u32).sum();
        assert_eq!(area, 8);
        assert_eq!(m[0], 1);
        assert_eq!(m[15], 1);
        assert_eq!(m[3], 0);
    }
}
