//! An openpi observation message → the policy's [`Observation`]s, checked against what the
//! policy was trained on ([`ObservationSpec`], from its `policy.json`).
//!
//! | key | value |
//! |---|---|
//! | `observation/images/<camera>` | uint8 `(H, W, 3)` RGB, upright; resized to the training frame size if it differs |
//! | `observation/state` | proprioception `(P,)`, any numeric dtype |
//! | `observation/environment_state` | the simulator's state vector `(S,)` (the `state` visual model) |
//! | `prompt` | the instruction (str); required with `reset` |
//! | `reset` | `true` on an episode's first message |
//! | `seed` | the episode's seed (int, default 0): seeds what the policy samples, as in `storm rollout` |
//!
//! Each per-frame array may carry a leading axis `T`, the frames since the previous message,
//! oldest first: `(T, H, W, 3)`, `(T, P)`, `(T, S)`. The policy keeps the earlier ones as its
//! frame history ([`crate::policy::Policy::act_chunk`]). Other keys are ignored, so a client
//! may send more cameras than the policy looks at.

use std::sync::Arc;

use super::msgpack::{decode, Dtype, NdArray, Value};
use crate::backbones::preprocess::{Preprocess, Resize};
use crate::data::episodes::{Frame, Image};
use crate::policy::export::PolicyInfo;
use crate::policy::visual::VisualKind;
use crate::policy::Observation;

pub const IMAGES_PREFIX: &str = "observation/images/";
pub const STATE: &str = "observation/state";
pub const ENVIRONMENT_STATE: &str = "observation/environment_state";
pub const PROMPT: &str = "prompt";
pub const RESET: &str = "reset";
pub const SEED: &str = "seed";

/// What a message must hold for one policy.
#[derive(Debug, Clone, PartialEq)]
pub struct ObservationSpec {
    /// The camera the policy looks at, and the frame size it was trained on; `None` for
    /// policies that see no image.
    pub camera: Option<(String, usize, usize)>,
    pub proprio_dim: usize,
    /// Whether the policy reads `observation/environment_state`.
    pub environment_state: bool,
    /// Frames one message may carry: the history plus a chunk is all a policy can use.
    pub max_frames: usize,
}

impl ObservationSpec {
    pub fn of(info: &PolicyInfo) -> Self {
        let vk = info.policy.visual;
        Self {
            camera: vk
                .needs_features()
                .then(|| (info.camera.clone(), info.frame_hw.0, info.frame_hw.1)),
            proprio_dim: info.proprio_norm.stats.dim(),
            environment_state: vk == VisualKind::State,
            max_frames: info.policy.history + info.policy.n_action_steps,
        }
    }

    /// The key of the camera's images.
    pub fn image_key(&self) -> Option<String> {
        self.camera
            .as_ref()
            .map(|(c, _, _)| format!("{IMAGES_PREFIX}{c}"))
    }
}

/// One decoded message.
#[derive(Debug, Clone)]
pub struct Request {
    pub reset: bool,
    pub prompt: Option<String>,
    pub seed: u64,
    /// The frames since the previous message, oldest first; at least one.
    pub frames: Vec<Observation>,
}

#[derive(Debug, thiserror::Error)]
pub enum RequestError {
    #[error(transparent)]
    Msgpack(#[from] super::msgpack::MsgpackError),
    #[error("the message is {0}, not a map of observations")]
    NotAMap(&'static str),
    #[error("`{key}`: {message}")]
    Field { key: String, message: String },
    #[error("`{key}` is missing (this policy needs {needs})")]
    Missing { key: String, needs: String },
}

fn field(key: &str, message: impl Into<String>) -> RequestError {
    RequestError::Field {
        key: key.into(),
        message: message.into(),
    }
}

/// Decode and check one message; `instruction` becomes every frame's instruction.
pub fn parse_request(
    msg: &[u8],
    spec: &ObservationSpec,
    instruction: Option<&str>,
) -> Result<Request, RequestError> {
    let v = decode(msg)?;
    if !matches!(v, Value::Map(_)) {
        return Err(RequestError::NotAMap(v.kind()));
    }
    let reset = match v.get(RESET) {
        None | Some(Value::Nil) => false,
        Some(Value::Bool(b)) => *b,
        Some(other) => return Err(field(RESET, format!("{} where a bool goes", other.kind()))),
    };
    let prompt = match v.get(PROMPT) {
        None | Some(Value::Nil) => None,
        Some(Value::Str(s)) => Some(s.to_string()),
        Some(Value::Bin(b)) => Some(
            std::str::from_utf8(b)
                .map_err(|_| field(PROMPT, "bytes that are not UTF-8"))?
                .to_string(),
        ),
        Some(other) => {
            return Err(field(
                PROMPT,
                format!("{} where the instruction goes", other.kind()),
            ))
        }
    };
    let seed = match v.get(SEED) {
        None | Some(Value::Nil) => 0,
        Some(Value::UInt(s)) => *s,
        Some(other) => {
            return Err(field(
                SEED,
                format!("{} where a non-negative integer goes", other.kind()),
            ))
        }
    };
    let array = |key: &str| -> Result<Option<NdArray<'_>>, RequestError> {
        match v.get(key) {
            None => Ok(None),
            Some(x) => match NdArray::from_value(x).map_err(|e| field(key, e))? {
                Some(a) => Ok(Some(a)),
                None => Err(field(key, format!("{} where a numpy array goes", x.kind()))),
            },
        }
    };
    let mut frames: Option<usize> = None;
    // The leading frame axis of a per-frame array whose one frame has `rank` dims.
    let mut count = |key: &str, a: &NdArray, rank: usize| -> Result<usize, RequestError> {
        let t = match a.shape.len() {
            r if r == rank => 1,
            r if r == rank + 1 => a.shape[0],
            _ => {
                return Err(field(
                    key,
                    format!(
                        "shape {:?}: one frame has {rank} dims, several a leading frame axis",
                        a.shape
                    ),
                ))
            }
        };
        if t == 0 || t > spec.max_frames {
            return Err(field(
                key,
                format!("{t} frames: send 1 to {} per message", spec.max_frames),
            ));
        }
        match frames {
            Some(n) if n != t => Err(field(
                key,
                format!("{t} frames where the other arrays have {n}"),
            )),
            _ => {
                frames = Some(t);
                Ok(t)
            }
        }
    };

    let state = array(STATE)?.ok_or_else(|| RequestError::Missing {
        key: STATE.into(),
        needs: format!("{}-d proprioception", spec.proprio_dim),
    })?;
    let t = count(STATE, &state, 1)?;
    let p = *state.shape.last().unwrap_or(&1);
    if p != spec.proprio_dim {
        return Err(field(
            STATE,
            format!(
                "{p}-d proprioception, the policy was trained on {}-d",
                spec.proprio_dim
            ),
        ));
    }
    if state.dtype == Dtype::Bool {
        return Err(field(STATE, "bool values where numbers go"));
    }
    let proprio: Vec<f32> = state.to_f64().into_iter().map(|x| x as f32).collect();

    let env_state = if spec.environment_state {
        let a = array(ENVIRONMENT_STATE)?.ok_or_else(|| RequestError::Missing {
            key: ENVIRONMENT_STATE.into(),
            needs: "the simulator's state vector (the `state` visual model)".into(),
        })?;
        count(ENVIRONMENT_STATE, &a, 1)?;
        Some((a.to_f64(), *a.shape.last().unwrap_or(&1)))
    } else {
        None
    };

    let images = match (&spec.camera, spec.image_key()) {
        (Some((camera, fh, fw)), Some(key)) => {
            let a = array(&key)?.ok_or_else(|| RequestError::Missing {
                key: key.clone(),
                needs: format!("camera `{camera}`'s uint8 (H, W, 3) RGB images"),
            })?;
            if a.dtype != Dtype::U8 {
                return Err(field(&key, format!("{:?} pixels: send uint8 RGB", a.dtype)));
            }
            count(&key, &a, 3)?;
            let r = a.shape.len();
            let (h, w, c) = (a.shape[r - 3], a.shape[r - 2], a.shape[r - 1]);
            if c != 3 || h == 0 || w == 0 {
                return Err(field(
                    &key,
                    format!("shape {:?}: images are (H, W, 3) RGB", a.shape),
                ));
            }
            let mut out = Vec::new();
            for px in a.data.chunks_exact(h * w * 3) {
                let rgb = if (h, w) == (*fh, *fw) {
                    px.to_vec()
                } else {
                    resize_rgb(px, h, w, *fh, *fw)
                        .map_err(|e| field(&key, format!("resizing: {e}")))?
                };
                out.push(Image {
                    camera: camera.clone(),
                    height: *fh,
                    width: *fw,
                    rgb,
                });
            }
            Some(out)
        }
        _ => None,
    };

    let t = frames.unwrap_or(t);
    let instruction: Arc<str> = Arc::from(prompt.as_deref().or(instruction).unwrap_or(""));
    let frames = (0..t)
        .map(|i| Observation {
            frame: Frame {
                images: images
                    .as_ref()
                    .map(|imgs| vec![imgs[i].clone()])
                    .unwrap_or_default(),
                proprio: proprio[i * p..(i + 1) * p].to_vec(),
                state: env_state
                    .as_ref()
                    .map(|(s, n)| s[i * n..(i + 1) * n].to_vec())
                    .unwrap_or_default(),
                sim_state: Vec::new(),
            },
            instruction: instruction.clone(),
        })
        .collect();
    Ok(Request {
        reset,
        prompt,
        seed,
        frames,
    })
}

/// An `h × w` RGB image resized to `out_h × out_w` with the backbones' resize (bicubic,
/// antialiased as Pillow's), rounded back to 8 bits.
pub fn resize_rgb(
    rgb: &[u8],
    h: usize,
    w: usize,
    out_h: usize,
    out_w: usize,
) -> candle_core::Result<Vec<u8>> {
    // Mean 0 and std 1/255 undo the preprocessing's rescale: the output is in pixel units.
    let pre = Preprocess {
        resize: Resize::Exact { h: out_h, w: out_w },
        mean: [0.0; 3],
        std: [1.0 / 255.0; 3],
    };
    let x = pre.apply(rgb, h, w, &candle_core::Device::Cpu)?;
    let px: Vec<f32> = x.permute((1, 2, 0))?.flatten_all()?.to_vec1()?;
    Ok(px
        .iter()
        .map(|v| v.round().clamp(0.0, 255.0) as u8)
        .collect())
}

#[cfg(test)]
mod tests {
    use super::super::msgpack::Writer;
    use super::*;

    fn spec() -> ObservationSpec {
        ObservationSpec {
            camera: Some(("corner4".into(), 4, 4)),
            proprio_dim: 2,
            environment_state: false,
            max_frames: 14,
        }
    }

    /// `(key, dtype, shape, bytes)` of each array of a message.
    type Arrays<'a> = Vec<(&'a str, &'a str, &'a [usize], Vec<u8>)>;

    /// A message with these arrays, a prompt and `reset`, as msgpack_numpy lays it out.
    fn message(arrays: &[(&str, &str, &[usize], Vec<u8>)], reset: bool) -> Vec<u8> {
        let mut w = Writer::new();
        w.map_len(arrays.len() + 2);
        for (k, dtype, shape, data) in arrays {
            w.str(k);
            w.ndarray(shape, dtype, data);
        }
        w.str("prompt");
        w.str("open the drawer");
        w.str("reset");
        w.bool(reset);
        w.buf
    }

    fn f32s(v: &[f32]) -> Vec<u8> {
        v.iter().flat_map(|x| x.to_le_bytes()).collect()
    }

    #[test]
    fn one_frame_and_a_stack_of_frames() {
        let img: Vec<u8> = (0..48).collect();
        let m = message(
            &[
                ("observation/images/corner4", "|u1", &[4, 4, 3], img.clone()),
                ("observation/state", "<f4", &[2], f32s(&[0.5, -1.0])),
                ("observation/images/other", "|u1", &[1, 1, 3], vec![0; 3]),
            ],
            true,
        );
        let r = parse_request(&m, &spec(), None).unwrap();
        assert!(r.reset);
        assert_eq!(r.prompt.as_deref(), Some("open the drawer"));
        assert_eq!(r.frames.len(), 1);
        let f = &r.frames[0].frame;
        assert_eq!(f.proprio, vec![0.5, -1.0]);
        assert_eq!(f.images.len(), 1, "only the policy's camera");
        assert_eq!(f.images[0].rgb, img);
        assert_eq!(&*r.frames[0].instruction, "open the drawer");

        let mut two = img.clone();
        two.extend(img.iter().map(|v| 255 - v));
        let m = message(
            &[
                ("observation/images/corner4", "|u1", &[2, 4, 4, 3], two),
                ("observation/state", "<f8", &[2, 2], {
                    [1.0f64, 2.0, 3.0, 4.0]
                        .iter()
                        .flat_map(|x| x.to_le_bytes())
                        .collect()
                }),
            ],
            false,
        );
        let r = parse_request(&m, &spec(), None).unwrap();
        assert_eq!(r.frames.len(), 2);
        assert_eq!(r.frames[1].frame.proprio, vec![3.0, 4.0]);
        assert_eq!(r.frames[1].frame.images[0].rgb[0], 255);
    }

    #[test]
    fn a_frame_of_another_size_is_resized_to_the_training_size() {
        // A constant image stays constant through the bicubic resize.
        let m = message(
            &[
                (
                    "observation/images/corner4",
                    "|u1",
                    &[8, 6, 3],
                    vec![77; 144],
                ),
                ("observation/state", "<f4", &[2], f32s(&[0.0, 0.0])),
            ],
            true,
        );
        let r = parse_request(&m, &spec(), None).unwrap();
        let im = &r.frames[0].frame.images[0];
        assert_eq!((im.height, im.width), (4, 4));
        assert_eq!(im.rgb, vec![77; 48]);
    }

    #[test]
    fn wrong_keys_dtypes_and_shapes_name_the_key() {
        let img = || vec![0u8; 48];
        let cases: Vec<(Arrays, &str)> = vec![
            (
                vec![("observation/state", "<f4", &[2], f32s(&[0.0, 0.0]))],
                "`observation/images/corner4` is missing",
            ),
            (
                vec![("observation/images/corner4", "|u1", &[4, 4, 3], img())],
                "`observation/state` is missing",
            ),
            (
                vec![
                    ("observation/images/corner4", "<f4", &[4, 4, 1], vec![0; 64]),
                    ("observation/state", "<f4", &[2], f32s(&[0.0, 0.0])),
                ],
                "`observation/images/corner4`: F32 pixels",
            ),
            (
                vec![
                    ("observation/images/corner4", "|u1", &[4, 4, 3], img()),
                    ("observation/state", "<f4", &[3], f32s(&[0.0, 0.0, 0.0])),
                ],
                "3-d proprioception, the policy was trained on 2-d",
            ),
            (
                vec![
                    (
                        "observation/images/corner4",
                        "|u1",
                        &[4, 16, 1],
                        vec![0; 64],
                    ),
                    ("observation/state", "<f4", &[2], f32s(&[0.0, 0.0])),
                ],
                "images are (H, W, 3) RGB",
            ),
            (
                vec![
                    (
                        "observation/images/corner4",
                        "|u1",
                        &[2, 4, 4, 3],
                        vec![0; 96],
                    ),
                    ("observation/state", "<f4", &[2], f32s(&[0.0, 0.0])),
                ],
                "2 frames where the other arrays have 1",
            ),
            (
                vec![
                    ("observation/images/corner4", "|u1", &[4, 4, 3], img()),
                    ("observation/state", "<f4", &[20, 2], vec![0; 160]),
                ],
                "20 frames: send 1 to 14",
            ),
        ];
        for (arrays, want) in cases {
            let m = message(&arrays, true);
            let e = parse_request(&m, &spec(), None).unwrap_err().to_string();
            assert!(e.contains(want), "{e:?} lacks {want:?}");
        }
        let e = parse_request(&[0x93, 1, 2, 3], &spec(), None)
            .unwrap_err()
            .to_string();
        assert!(e.contains("an array, not a map"), "{e}");
    }
}
