//! VG-COCO as CTRL-O stores it: webdataset tar shards whose members are `<key>.<field>.npy[.gz]`
//! and `<key>.<field>.json[.gz]` (docs/stage1.md#datasets; `tests/fixtures/README.md` lists the
//! fields).
//!
//! A shard is indexed once (member headers only, seeking past the data), so samples can be read in
//! any order, as a shuffled loader needs. Images are stored **BGR** (written with OpenCV) and are
//! turned to RGB here. `instance_mask` is either one binary map per instance, `(n, H, W[, 1])` as
//! in the converted shards, or one integer-coded map `(H, W[, 1])` where value `v > 0` is instance
//! `v − 1`. `name`, `selected_indices` and `contrastive_loss_mask` describe CTRL-O's slot binding
//! (7 slots, free ones named "other", index −1); `name_embedding` (LLM2Vec, unused by STORM) is left
//! encoded.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use super::image::RgbImage;
use super::npy::{self, NpyArray};
use super::{check_index, DataError, ImageRecord, Mask, FREE_NAME};

const BLOCK: u64 = 512;

/// One tar member: where its bytes start in the shard and how many there are.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TarMember {
    pub name: String,
    pub offset: u64,
    pub size: u64,
}

/// The regular-file members of a tar archive, in order. Reads only headers. A header with a bad
/// checksum, a member running past the end of the file or a missing end-of-archive block is an
/// error naming the byte offset: a shard cut short by an interrupted download must not pass as a
/// smaller dataset.
pub fn index_tar(path: &Path) -> Result<Vec<TarMember>, DataError> {
    let mut f = File::open(path).map_err(|e| DataError::io(path, e))?;
    let len = f.metadata().map_err(|e| DataError::io(path, e))?.len();
    let tar_err = |offset: u64, message: String| DataError::Tar {
        path: path.to_path_buf(),
        offset,
        message,
    };
    let mut members = Vec::new();
    let mut pos = 0u64;
    let mut long_name: Option<String> = None;
    loop {
        if pos + BLOCK > len {
            return Err(tar_err(
                pos,
                if pos == len {
                    "the file ends without the end-of-archive block".into()
                } else if pos > len {
                    // A damaged size field sent the walk past the end (found by tests/parsers.rs).
                    format!("the file ends at byte {len}, before this header")
                } else {
                    format!("the file ends {} bytes into a header", len - pos)
                },
            ));
        }
        let mut h = [0u8; BLOCK as usize];
        f.seek(SeekFrom::Start(pos))
            .map_err(|e| DataError::io(path, e))?;
        f.read_exact(&mut h).map_err(|e| DataError::io(path, e))?;
        if h.iter().all(|&b| b == 0) {
            return Ok(members);
        }
        let stored = parse_octal(&h[148..156])
            .ok_or_else(|| tar_err(pos, "unreadable header checksum".into()))?;
        let computed: u64 = h
            .iter()
            .enumerate()
            .map(|(i, &b)| {
                if (148..156).contains(&i) {
                    b' ' as u64
                } else {
                    b as u64
                }
            })
            .sum();
        if stored != computed {
            return Err(tar_err(
                pos,
                format!("header checksum {stored} != computed {computed} (not a tar file?)"),
            ));
        }
        let size = parse_size(&h[124..136])
            .ok_or_else(|| tar_err(pos, "unreadable member size".into()))?;
        let data = pos + BLOCK;
        let mut name = cstr(&h[0..100]);
        if &h[257..262] == b"ustar" {
            let prefix = cstr(&h[345..500]);
            if !prefix.is_empty() {
                name = format!("{prefix}/{name}");
            }
        }
        if data + size > len {
            return Err(tar_err(
                pos,
                format!("member {name} needs {size} bytes from byte {data} but the file ends at byte {len}"),
            ));
        }
        let read_data = |f: &mut File| -> Result<Vec<u8>, DataError> {
            let mut buf = vec![0u8; size as usize];
            f.read_exact(&mut buf).map_err(|e| DataError::io(path, e))?;
            Ok(buf)
        };
        match h[156] {
            b'0' | 0 | b'7' => {
                members.push(TarMember {
                    name: long_name.take().unwrap_or(name),
                    offset: data,
                    size,
                });
            }
            // GNU long name: the data is the next member's name.
            b'L' => long_name = Some(cstr(&read_data(&mut f)?)),
            // POSIX extended header: its `path` record is the next member's name.
            b'x' => {
                if let Some(p) = pax_path(&read_data(&mut f)?) {
                    long_name = Some(p);
                }
            }
            // Directories, links, global headers: no sample data.
            _ => {}
        }
        pos = data + size.div_ceil(BLOCK) * BLOCK;
    }
}

fn cstr(b: &[u8]) -> String {
    let end = b.iter().position(|&c| c == 0).unwrap_or(b.len());
    String::from_utf8_lossy(&b[..end]).into_owned()
}

fn parse_octal(b: &[u8]) -> Option<u64> {
    let s = cstr(b);
    let s = s.trim_matches(|c: char| c == ' ' || c == '\0');
    if s.is_empty() {
        return Some(0);
    }
    u64::from_str_radix(s, 8).ok()
}

/// Size field: octal, or GNU base-256 (high bit of the first byte set) for members over 8 GiB.
fn parse_size(b: &[u8]) -> Option<u64> {
    if b[0] & 0x80 != 0 {
        let mut v = (b[0] & 0x7f) as u64;
        for &c in &b[1..] {
            v = v.checked_mul(256)? + c as u64;
        }
        return Some(v);
    }
    parse_octal(b)
}

/// The `path=` record of a pax header (`"<len> path=<value>\n"` records).
fn pax_path(data: &[u8]) -> Option<String> {
    let text = String::from_utf8_lossy(data);
    text.lines().find_map(|line| {
        let (_, rec) = line.split_once(' ')?;
        rec.strip_prefix("path=").map(str::to_string)
    })
}

/// webdataset's `base_plus_ext`: the key is the path up to the first dot of the file name, the field
/// the rest (`"a/1000.image.npy.gz"` → `("a/1000", "image.npy.gz")`).
pub fn split_key(name: &str) -> Option<(&str, &str)> {
    let base_start = name.rfind('/').map_or(0, |i| i + 1);
    let dot = name[base_start..].find('.')? + base_start;
    Some((&name[..dot], &name[dot + 1..]))
}

#[derive(Debug, Clone)]
struct SampleIndex {
    shard: usize,
    key: String,
    /// Field with its extensions (`"image.npy.gz"`) → member.
    fields: BTreeMap<String, TarMember>,
}

/// A set of VG-COCO shards, indexed by sample.
#[derive(Debug, Clone)]
pub struct VgCocoDataset {
    shards: Vec<PathBuf>,
    samples: Vec<SampleIndex>,
}

/// Every field of one sample, decoded. Optional fields absent from the shard are empty.
#[derive(Debug, Clone, PartialEq)]
pub struct VgSample {
    pub key: String,
    /// RGB (turned around from the stored BGR).
    pub image: RgbImage,
    /// Slot names as stored (CTRL-O: 7 names, free slots "other").
    pub names: Vec<String>,
    /// One binary mask per instance.
    pub instance_masks: Vec<Mask>,
    /// Per instance `[x1, y1, x2, y2]` in pixels.
    pub instance_bbox: Vec<[f32; 4]>,
    pub instance_category: Vec<i64>,
    /// Per slot `[x, y]` in pixels, `[-1, -1]` for free slots.
    pub bbox_centroids: Vec<[f32; 2]>,
    /// Per slot the instance it is bound to, −1 for free slots.
    pub selected_indices: Vec<i64>,
    /// Per slot 1 if conditioned.
    pub contrastive_loss_mask: Vec<i64>,
}

impl VgCocoDataset {
    /// Open one shard (`.tar`) or every `*.tar` directly inside a directory (sorted by name).
    pub fn open(root: &Path) -> Result<Self, DataError> {
        let shards = if root.is_dir() {
            let mut v: Vec<PathBuf> = std::fs::read_dir(root)
                .map_err(|e| DataError::io(root, e))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.is_file() && p.extension().is_some_and(|e| e == "tar"))
                .collect();
            v.sort();
            if v.is_empty() {
                return Err(DataError::invalid(root, "no .tar shards in this folder"));
            }
            v
        } else {
            vec![root.to_path_buf()]
        };
        let mut samples: Vec<SampleIndex> = Vec::new();
        for (s, shard) in shards.iter().enumerate() {
            let mut by_key: BTreeMap<String, usize> = BTreeMap::new();
            for m in index_tar(shard)? {
                // Members without a field (no dot), e.g. stray files, are not sample data.
                let Some((key, field)) = split_key(&m.name) else {
                    continue;
                };
                let (key, field) = (key.to_string(), field.to_string());
                let idx = *by_key.entry(key.clone()).or_insert_with(|| {
                    samples.push(SampleIndex {
                        shard: s,
                        key: key.clone(),
                        fields: BTreeMap::new(),
                    });
                    samples.len() - 1
                });
                if samples[idx].fields.contains_key(&field) {
                    return Err(DataError::Member {
                        path: shard.clone(),
                        member: m.name.clone(),
                        message: format!("sample {key} has field {field} twice"),
                    });
                }
                samples[idx].fields.insert(field, m);
            }
        }
        Ok(Self { shards, samples })
    }

    pub fn len(&self) -> usize {
        self.samples.len()
    }

    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    pub fn shards(&self) -> &[PathBuf] {
        &self.shards
    }

    pub fn key(&self, index: usize) -> &str {
        &self.samples[index].key
    }

    /// The stored fields of sample `index`, with their extensions (`"image.npy.gz"`).
    pub fn fields(&self, index: usize) -> Vec<&str> {
        self.samples[index]
            .fields
            .keys()
            .map(String::as_str)
            .collect()
    }

    /// The bytes of field `field` (without extension, e.g. `"image"`) of sample `index`, gunzipped
    /// if stored `.gz`, with the member's name; `None` if the sample lacks the field.
    pub fn raw_field(
        &self,
        index: usize,
        field: &str,
    ) -> Result<Option<(String, Vec<u8>)>, DataError> {
        check_index(index, self.len())?;
        let s = &self.samples[index];
        let shard = &self.shards[s.shard];
        // "name" must find "name.json", not "name_embedding.npy.gz": the field ends at a dot.
        let found = s.fields.iter().find(|(f, _)| {
            f.strip_prefix(field)
                .is_some_and(|rest| rest.starts_with('.'))
        });
        let Some((_, m)) = found else { return Ok(None) };
        let mut f = File::open(shard).map_err(|e| DataError::io(shard, e))?;
        f.seek(SeekFrom::Start(m.offset))
            .map_err(|e| DataError::io(shard, e))?;
        let mut buf = vec![0u8; m.size as usize];
        f.read_exact(&mut buf)
            .map_err(|e| DataError::io(shard, e))?;
        if m.name.ends_with(".gz") {
            let mut out = Vec::new();
            flate2::read::MultiGzDecoder::new(buf.as_slice())
                .read_to_end(&mut out)
                .map_err(|e| DataError::Member {
                    path: shard.clone(),
                    member: m.name.clone(),
                    message: format!("gzip: {e}"),
                })?;
            buf = out;
        }
        Ok(Some((m.name.clone(), buf)))
    }

    fn member_err(&self, index: usize, member: &str, message: impl Into<String>) -> DataError {
        DataError::Member {
            path: self.shards[self.samples[index].shard].clone(),
            member: member.to_string(),
            message: message.into(),
        }
    }

    fn npy_field(
        &self,
        index: usize,
        field: &str,
        required: bool,
    ) -> Result<Option<(String, NpyArray)>, DataError> {
        match self.raw_field(index, field)? {
            Some((member, bytes)) => {
                if !member.trim_end_matches(".gz").ends_with(".npy") {
                    return Err(self.member_err(index, &member, "expected a .npy[.gz] member"));
                }
                let a = npy::parse(&bytes)
                    .map_err(|e| self.member_err(index, &member, e.to_string()))?;
                Ok(Some((member, a)))
            }
            None if required => Err(self.missing(index, field)),
            None => Ok(None),
        }
    }

    fn missing(&self, index: usize, field: &str) -> DataError {
        DataError::invalid(
            &self.shards[self.samples[index].shard],
            format!(
                "sample {} has no {field} field (has: {})",
                self.key(index),
                self.fields(index).join(", ")
            ),
        )
    }

    /// Decode every field STORM uses of sample `index`.
    pub fn sample(&self, index: usize) -> Result<VgSample, DataError> {
        check_index(index, self.len())?;
        let key = self.key(index).to_string();

        let (member, img) = self.npy_field(index, "image", true)?.expect("required");
        let image = match (img.shape.as_slice(), img.as_u8()) {
            ([h, w, 3], Some(bgr)) => RgbImage::from_bgr(*h, *w, bgr.to_vec()),
            _ => {
                return Err(self.member_err(
                    index,
                    &member,
                    format!(
                        "image must be (H, W, 3) uint8 BGR, got shape {:?}",
                        img.shape
                    ),
                ))
            }
        };
        let (h, w) = (image.height, image.width);

        let names: Vec<String> = match self.raw_field(index, "name")? {
            Some((member, bytes)) => serde_json::from_slice(&bytes).map_err(|e| {
                self.member_err(
                    index,
                    &member,
                    format!("expected a JSON list of strings: {e}"),
                )
            })?,
            None => return Err(self.missing(index, "name")),
        };

        let (member, m) = self
            .npy_field(index, "instance_mask", true)?
            .expect("required");
        let instance_masks =
            masks_from_array(&m, h, w).map_err(|e| self.member_err(index, &member, e))?;
        let n = instance_masks.len();

        let per_row =
            |field: &str, cols: usize, rows: Option<usize>| -> Result<Vec<f32>, DataError> {
                let Some((member, a)) = self.npy_field(index, field, false)? else {
                    return Ok(Vec::new());
                };
                let ok_shape = a.shape.len() == 2
                    && a.shape[1] == cols
                    && rows.is_none_or(|r| a.shape[0] == r);
                let ok_empty = a.is_empty();
                if !ok_shape && !ok_empty {
                    return Err(self.member_err(
                        index,
                        &member,
                        format!("expected shape (rows, {cols}), got {:?}", a.shape),
                    ));
                }
                Ok(a.to_f32())
            };
        let instance_bbox: Vec<[f32; 4]> = per_row("instance_bbox", 4, Some(n))?
            .chunks_exact(4)
            .map(|c| [c[0], c[1], c[2], c[3]])
            .collect();
        let bbox_centroids: Vec<[f32; 2]> = per_row("bbox_centroids", 2, None)?
            .chunks_exact(2)
            .map(|c| [c[0], c[1]])
            .collect();

        let ints = |field: &str| -> Result<Vec<i64>, DataError> {
            let Some((member, a)) = self.npy_field(index, field, false)? else {
                return Ok(Vec::new());
            };
            if a.shape.len() != 1 {
                return Err(self.member_err(
                    index,
                    &member,
                    format!("expected a vector, got shape {:?}", a.shape),
                ));
            }
            a.to_i64()
                .ok_or_else(|| self.member_err(index, &member, "expected integers"))
        };
        let instance_category = ints("instance_category")?;
        if !instance_category.is_empty() && instance_category.len() != n {
            return Err(self.member_err(
                index,
                "instance_category",
                format!(
                    "{} categories for {n} instance masks",
                    instance_category.len()
                ),
            ));
        }
        let selected_indices = ints("selected_indices")?;
        if let Some(&bad) = selected_indices.iter().find(|&&s| s < -1 || s >= n as i64) {
            return Err(self.member_err(
                index,
                "selected_indices",
                format!("index {bad} does not name one of the {n} instances"),
            ));
        }
        let contrastive_loss_mask = ints("contrastive_loss_mask")?;
        Ok(VgSample {
            key,
            image,
            names,
            instance_masks,
            instance_bbox,
            instance_category,
            bbox_centroids,
            selected_indices,
            contrastive_loss_mask,
        })
    }

    /// Sample `index` as an [`ImageRecord`]: one object per instance mask, named by the slot bound to
    /// it (`selected_indices`), or by position when the shard stores one name per instance; an
    /// instance no slot names gets [`FREE_NAME`]. VG-COCO has no ignore regions.
    pub fn record(&self, index: usize) -> Result<ImageRecord, DataError> {
        let s = self.sample(index)?;
        let n = s.instance_masks.len();
        let mut names = vec![FREE_NAME.to_string(); n];
        if !s.selected_indices.is_empty() {
            for (slot, &inst) in s.selected_indices.iter().enumerate() {
                if inst >= 0 {
                    let name = s.names.get(slot).ok_or_else(|| {
                        self.member_err(
                            index,
                            "name",
                            format!("slot {slot} is bound but there are {} names", s.names.len()),
                        )
                    })?;
                    names[inst as usize] = name.clone();
                }
            }
        } else {
            for (dst, src) in names.iter_mut().zip(&s.names) {
                dst.clone_from(src);
            }
        }
        let class_ids = if s.instance_category.is_empty() {
            vec![0; n]
        } else {
            s.instance_category
                .iter()
                .map(|&c| {
                    u32::try_from(c).map_err(|_| {
                        self.member_err(index, "instance_category", format!("category {c}"))
                    })
                })
                .collect::<Result<Vec<_>, _>>()?
        };
        let (h, w) = (s.image.height, s.image.width);
        Ok(ImageRecord {
            id: s.key,
            image: s.image,
            masks: s.instance_masks,
            class_ids,
            names,
            ignore: Mask::zeros(h, w),
        })
    }
}

/// Instance masks from a stored array at image size `h × w`.
fn masks_from_array(a: &NpyArray, h: usize, w: usize) -> Result<Vec<Mask>, String> {
    let values = a.to_i64().ok_or("instance_mask must hold integers")?;
    let shape = a.shape.as_slice();
    let per_instance = match shape {
        [_, hh, ww, 1] | [_, hh, ww] if (*hh, *ww) == (h, w) => true,
        [hh, ww] | [hh, ww, 1] if (*hh, *ww) == (h, w) => false,
        _ => {
            return Err(format!(
                "instance_mask shape {shape:?} fits neither (n, {h}, {w}[, 1]) nor ({h}, {w}[, 1])"
            ))
        }
    };
    if per_instance {
        Ok(values
            .chunks_exact(h * w)
            .map(|c| Mask {
                height: h,
                width: w,
                data: c.iter().map(|&v| (v != 0) as u8).collect(),
            })
            .collect())
    } else {
        let max = values.iter().copied().max().unwrap_or(0);
        if values.iter().any(|&v| v < 0) {
            return Err("integer-coded instance_mask has negative values".into());
        }
        Ok((1..=max)
            .map(|id| Mask {
                height: h,
                width: w,
                data: values.iter().map(|&v| (v == id) as u8).collect(),
            })
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_split_at_the_first_dot_of_the_file_name() {
        assert_eq!(
            split_key("1000.image.npy.gz"),
            Some(("1000", "image.npy.gz"))
        );
        assert_eq!(
            split_key("a.b/1000.name.json"),
            Some(("a.b/1000", "name.json"))
        );
        assert_eq!(split_key("README"), None);
    }

    #[test]
    fn integer_coded_maps_become_one_mask_per_value() {
        let a = NpyArray {
            shape: vec![2, 3, 1],
            data: npy::NpyData::U8(vec![0, 1, 1, 2, 0, 2]),
        };
        let m = masks_from_array(&a, 2, 3).unwrap();
        assert_eq!(m.len(), 2);
        assert_eq!(m[0].data, vec![0, 1, 1, 0, 0, 0]);
        assert_eq!(m[1].data, vec![0, 0, 0, 1, 0, 1]);
        let wrong = NpyArray {
            shape: vec![3, 2],
            data: npy::NpyData::U8(vec![0; 6]),
        };
        assert!(masks_from_array(&wrong, 2, 3).is_err());
    }

    /// A ustar header block for `name` with `size` bytes of type `kind`, checksum filled in.
    fn header(name: &str, size: usize, kind: u8) -> Vec<u8> {
        let mut h = vec![0u8; 512];
        h[..name.len()].copy_from_slice(name.as_bytes());
        h[100..107].copy_from_slice(b"0000644");
        h[124..135].copy_from_slice(format!("{size:011o}").as_bytes());
        h[156] = kind;
        h[257..263].copy_from_slice(b"ustar\0");
        h[263..265].copy_from_slice(b"00");
        h[148..156].copy_from_slice(b"        ");
        let sum: u32 = h.iter().map(|&b| b as u32).sum();
        h[148..155].copy_from_slice(format!("{sum:06o}\0").as_bytes());
        h
    }

    fn with_data(mut block: Vec<u8>, data: &[u8]) -> Vec<u8> {
        block.extend_from_slice(data);
        block.resize(block.len() + (512 - data.len() % 512) % 512, 0);
        block
    }

    #[test]
    fn long_names_from_gnu_and_pax_headers_name_the_next_member() {
        let long = format!("{}/1000.name.json", "d".repeat(120));
        let pax_name = format!("{}/1001.name.json", "e".repeat(130));
        let pax_rec = format!("{} path={pax_name}\n", pax_name.len() + 10);
        let mut tar = Vec::new();
        tar.extend(with_data(
            header("././@LongLink", long.len() + 1, b'L'),
            format!("{long}\0").as_bytes(),
        ));
        tar.extend(with_data(header("ignored", 2, b'0'), b"[]"));
        tar.extend(with_data(
            header("PaxHeader", pax_rec.len(), b'x'),
            pax_rec.as_bytes(),
        ));
        tar.extend(with_data(header("short", 5, b'0'), b"[\"a\"]"));
        tar.extend(header("dir/", 0, b'5'));
        tar.extend(with_data(header("1002.name.json", 2, 0), b"[]"));
        tar.extend(vec![0u8; 1024]);
        let path = std::env::temp_dir().join(format!("storm-tar-{}.tar", std::process::id()));
        std::fs::write(&path, &tar).unwrap();
        let members = index_tar(&path).unwrap();
        std::fs::remove_file(&path).unwrap();
        let names: Vec<&str> = members.iter().map(|m| m.name.as_str()).collect();
        assert_eq!(names, [long.as_str(), pax_name.as_str(), "1002.name.json"]);
        assert_eq!((members[1].size, members[2].size), (5, 2));
        // Offsets point at the data: the long-name member's data follows its own header.
        assert_eq!(members[0].offset, 512 * 3);
    }

    #[test]
    fn octal_and_base256_sizes() {
        assert_eq!(parse_size(b"00000001750\0"), Some(1000));
        let mut b = [0u8; 12];
        b[0] = 0x80;
        b[10] = 1;
        b[11] = 2;
        assert_eq!(parse_size(&b), Some(258));
        assert_eq!(
            pax_path(b"30 path=a/very/long/name.json\n"),
            Some("a/very/long/name.json".into())
        );
    }
}
