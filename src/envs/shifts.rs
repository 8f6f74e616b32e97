//! Out-of-distribution shifts (paper §IV: new distractors, lighting, textures, and the wider
//! robustness set of docs/shifts.md), applied at reset from random streams seeded by the
//! episode seed; the recipes are in `python/storm_envs/shifts.py`.
//!
//! A setting is `none`, or one or more components joined by `+`, each `kind[:variant][=severity]`:
//!
//! | component | what | severity |
//! |---|---|---|
//! | `lighting:dark\|bright\|coloured\|side` | the original lighting draws | — |
//! | `lighting:dark\|bright\|coloured\|side=S` | the same look at intensity level S | 1..=5 |
//! | `texture` | table, floor (and LIBERO's walls) from a held-out texture set | — |
//! | `distractors:easy\|medium\|hard`, `distractors=N` | N primitive shapes (1 / 3 / 10) | N 1..=10 |
//! | `objects:easy\|medium\|hard`, `objects=N` | N scanned / modelled meshes (1 / 3 / 10) | N 1..=10 |
//! | `camera:pose=S` | every camera moved S cm and turned S° around itself | 1..=20 |
//! | `noise:gaussian\|saltpepper\|blur\|jpeg=S` | pixel noise on every frame | 1..=5 |
//! | `robot:joints=S` | arm joints perturbed at reset (±0.04·S rad) | 1..=5 |
//! | `layout:range=S` | object positions beyond the training range (MetaWorld) | 1..=5 |
//! | `language:paraphrase=K` | the K-th fixed paraphrase of the instruction | 1..=3 |
//!
//! The four original names (`lighting:dark`, `texture`, `distractors:medium`, …) stay what they
//! were: the same [`Shift`] variants, the same random stream and the same `shift_params`, so
//! tables made before the grammar reproduce. Each kind appears at most once in a setting, and
//! the components are kept in one canonical order, so `a+b` and `b+a` are one setting.

use serde::{Deserialize, Serialize};

use super::EnvError;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Shift {
    None,
    Lighting(LightingLevel),
    Texture,
    Distractors(DistractorLevel),
    /// Every other setting of the grammar (a single new component, or several).
    Composed(Components),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum LightingLevel {
    Dark,
    Bright,
    Coloured,
    Side,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum DistractorLevel {
    Easy,
    Medium,
    Hard,
}

impl DistractorLevel {
    pub fn count(self) -> u8 {
        match self {
            DistractorLevel::Easy => 1,
            DistractorLevel::Medium => 3,
            DistractorLevel::Hard => 10,
        }
    }
}

/// How many distractors: a named level (as written) or a count.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Amount {
    Level(DistractorLevel),
    Count(u8),
}

impl Amount {
    pub fn count(self) -> u8 {
        match self {
            Amount::Level(l) => l.count(),
            Amount::Count(n) => n,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum NoiseKind {
    Gaussian,
    SaltPepper,
    Blur,
    Jpeg,
}

/// One shift of a setting. The declaration order is the order components are applied in (and
/// written in): the scene first, the robot and objects next, pixel noise on the finished frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Component {
    /// Object positions drawn beyond the training range, level 1..=5.
    Layout(u8),
    /// Camera moved by S cm and turned by S degrees, S 1..=20.
    Camera(u8),
    /// A lighting look; `None` is the original random draw, `Some(S)` intensity level S.
    Lighting(LightingLevel, Option<u8>),
    Texture,
    /// Arm joints perturbed at reset, level 1..=5.
    Robot(u8),
    /// Primitive shapes (the original distractors).
    Distractors(Amount),
    /// Scanned and modelled meshes (LIBERO's object sets).
    Objects(Amount),
    Noise(NoiseKind, u8),
    /// The K-th paraphrase of the instruction, K 1..=3.
    Language(u8),
}

/// The most components one setting holds (one per kind would be nine; four is plenty and keeps
/// [`Shift`] `Copy`).
pub const MAX_COMPONENTS: usize = 4;

/// Up to [`MAX_COMPONENTS`] components, distinct kinds, in canonical order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Components([Option<Component>; MAX_COMPONENTS]);

impl Components {
    pub fn iter(&self) -> impl Iterator<Item = &Component> {
        self.0.iter().flatten()
    }
}

/// Whether a shift only changes what the cameras see (not the physics, not the instruction).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Effect {
    Visual,
    Physical,
    Language,
}

impl Component {
    /// The kind's name (the grammar's first word).
    pub fn kind(&self) -> &'static str {
        match self {
            Component::Layout(_) => "layout",
            Component::Camera(_) => "camera",
            Component::Lighting(..) => "lighting",
            Component::Texture => "texture",
            Component::Robot(_) => "robot",
            Component::Distractors(_) => "distractors",
            Component::Objects(_) => "objects",
            Component::Noise(..) => "noise",
            Component::Language(_) => "language",
        }
    }

    /// The variant word after `:` ("" when none is written).
    pub fn variant(&self) -> &'static str {
        match self {
            Component::Layout(_) => "range",
            Component::Camera(_) => "pose",
            Component::Lighting(l, _) => match l {
                LightingLevel::Dark => "dark",
                LightingLevel::Bright => "bright",
                LightingLevel::Coloured => "coloured",
                LightingLevel::Side => "side",
            },
            Component::Texture => "",
            Component::Robot(_) => "joints",
            Component::Distractors(a) | Component::Objects(a) => match a {
                Amount::Level(DistractorLevel::Easy) => "easy",
                Amount::Level(DistractorLevel::Medium) => "medium",
                Amount::Level(DistractorLevel::Hard) => "hard",
                Amount::Count(_) => "",
            },
            Component::Noise(k, _) => match k {
                NoiseKind::Gaussian => "gaussian",
                NoiseKind::SaltPepper => "saltpepper",
                NoiseKind::Blur => "blur",
                NoiseKind::Jpeg => "jpeg",
            },
            Component::Language(_) => "paraphrase",
        }
    }

    /// The severity written after `=`, or for the named distractor levels their count; `None`
    /// for the components that have one level only (`texture`, the original lighting looks).
    pub fn severity(&self) -> Option<u32> {
        match *self {
            Component::Layout(s)
            | Component::Camera(s)
            | Component::Robot(s)
            | Component::Noise(_, s)
            | Component::Language(s) => Some(s.into()),
            Component::Lighting(_, s) => s.map(u32::from),
            Component::Texture => None,
            Component::Distractors(a) | Component::Objects(a) => Some(a.count().into()),
        }
    }

    pub fn effect(&self) -> Effect {
        match self {
            Component::Layout(_) | Component::Robot(_) => Effect::Physical,
            Component::Language(_) => Effect::Language,
            _ => Effect::Visual,
        }
    }

    /// `(kind, variant, severity)` as the Python side takes them: the severity as written
    /// (`None` for the named levels, whose count Python knows).
    pub fn python_args(&self) -> (&'static str, &'static str, Option<u32>) {
        let written = match *self {
            Component::Distractors(Amount::Level(_)) | Component::Objects(Amount::Level(_)) => None,
            _ => self.severity(),
        };
        (self.kind(), self.variant(), written)
    }
}

impl std::fmt::Display for Component {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let (kind, variant, severity) = self.python_args();
        write!(f, "{kind}")?;
        if !variant.is_empty() {
            write!(f, ":{variant}")?;
        }
        if let Some(s) = severity {
            write!(f, "={s}")?;
        }
        Ok(())
    }
}

impl Shift {
    /// The original shifts other than `none`, for sweeps and tests.
    pub const OOD: [Shift; 8] = [
        Shift::Lighting(LightingLevel::Dark),
        Shift::Lighting(LightingLevel::Bright),
        Shift::Lighting(LightingLevel::Coloured),
        Shift::Lighting(LightingLevel::Side),
        Shift::Texture,
        Shift::Distractors(DistractorLevel::Easy),
        Shift::Distractors(DistractorLevel::Medium),
        Shift::Distractors(DistractorLevel::Hard),
    ];

    /// The components of this setting, in application order (none for `none`).
    pub fn components(&self) -> Vec<Component> {
        match *self {
            Shift::None => vec![],
            Shift::Lighting(l) => vec![Component::Lighting(l, None)],
            Shift::Texture => vec![Component::Texture],
            Shift::Distractors(d) => vec![Component::Distractors(Amount::Level(d))],
            Shift::Composed(c) => c.iter().copied().collect(),
        }
    }

    /// The setting made of `parts` (any order): an original variant when it is one, else
    /// [`Shift::Composed`]. Fails on two components of one kind or more than
    /// [`MAX_COMPONENTS`].
    pub fn from_components(parts: &[Component]) -> Result<Shift, String> {
        let mut v = parts.to_vec();
        v.sort();
        for w in v.windows(2) {
            if w[0].kind() == w[1].kind() {
                return Err(format!("`{}` and `{}`: each kind at most once", w[0], w[1]));
            }
        }
        Ok(match v.as_slice() {
            [] => Shift::None,
            [Component::Lighting(l, None)] => Shift::Lighting(*l),
            [Component::Texture] => Shift::Texture,
            [Component::Distractors(Amount::Level(d))] => Shift::Distractors(*d),
            _ if v.len() > MAX_COMPONENTS => {
                return Err(format!("at most {MAX_COMPONENTS} components"))
            }
            _ => {
                let mut a = [None; MAX_COMPONENTS];
                for (slot, c) in a.iter_mut().zip(v) {
                    *slot = Some(c);
                }
                Shift::Composed(Components(a))
            }
        })
    }

    /// Does any component change the physics (the initial state)? Visual-only settings leave
    /// the state trajectory of a fixed action sequence unchanged (tests/shifts.rs).
    pub fn is_visual_only(&self) -> bool {
        self.components()
            .iter()
            .all(|c| c.effect() == Effect::Visual)
    }

    /// The paraphrase index (1-based) a `language` component asks for.
    pub fn paraphrase(&self) -> Option<usize> {
        self.components().iter().find_map(|c| match c {
            Component::Language(k) => Some(*k as usize),
            _ => None,
        })
    }

    /// Number of primitive distractors this setting adds.
    pub fn distractor_count(&self) -> usize {
        self.components()
            .iter()
            .map(|c| match c {
                Component::Distractors(a) => a.count() as usize,
                _ => 0,
            })
            .sum()
    }
}

impl std::fmt::Display for Shift {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let parts = self.components();
        if parts.is_empty() {
            return write!(f, "none");
        }
        for (i, c) in parts.iter().enumerate() {
            if i > 0 {
                write!(f, "+")?;
            }
            write!(f, "{c}")?;
        }
        Ok(())
    }
}

const SHIFT_HELP: &str = "expected none or components joined by `+`: \
     lighting:dark|bright|coloured|side[=1..5], texture, distractors:easy|medium|hard, \
     distractors=1..10, objects:easy|medium|hard, objects=1..10, camera:pose=1..20, \
     noise:gaussian|saltpepper|blur|jpeg=1..5, robot:joints=1..5, layout:range=1..5, \
     language:paraphrase=1..3";

/// One component from its text, or the reason it is not one.
fn parse_component(token: &str) -> Result<Component, String> {
    let (head, severity) = match token.split_once('=') {
        Some((h, s)) => (h, Some(s)),
        None => (token, None),
    };
    let (kind, variant) = head.split_once(':').unwrap_or((head, ""));
    let level = |max: u8| -> Result<u8, String> {
        let s = severity.ok_or_else(|| format!("`{token}` needs a severity `=1..{max}`"))?;
        match s.parse::<u8>() {
            Ok(n) if (1..=max).contains(&n) => Ok(n),
            _ => Err(format!("severity `{s}` of `{token}` is not in 1..{max}")),
        }
    };
    let no_severity = || match severity {
        Some(s) => Err(format!("`{head}` takes no severity (got `={s}`)")),
        None => Ok(()),
    };
    let amount = || -> Result<Amount, String> {
        let named = match variant {
            "easy" => Some(DistractorLevel::Easy),
            "medium" => Some(DistractorLevel::Medium),
            "hard" => Some(DistractorLevel::Hard),
            "" => None,
            v => return Err(format!("unknown {kind} level `{v}` in `{token}`")),
        };
        match named {
            Some(l) => no_severity().map(|_| Amount::Level(l)),
            None => level(10).map(Amount::Count),
        }
    };
    let only = |expected: &str| -> Result<(), String> {
        if variant == expected {
            Ok(())
        } else {
            Err(format!(
                "unknown {kind} variant `{variant}` in `{token}` (expected `{kind}:{expected}`)"
            ))
        }
    };
    Ok(match kind {
        "lighting" => {
            let l = match variant {
                "dark" => LightingLevel::Dark,
                "bright" => LightingLevel::Bright,
                "coloured" | "colored" => LightingLevel::Coloured,
                "side" => LightingLevel::Side,
                v => return Err(format!("unknown lighting level `{v}` in `{token}`")),
            };
            Component::Lighting(l, severity.map(|_| level(5)).transpose()?)
        }
        "texture" => {
            if !variant.is_empty() {
                return Err(format!("`texture` takes no variant (got `{variant}`)"));
            }
            no_severity()?;
            Component::Texture
        }
        "distractors" => Component::Distractors(amount()?),
        "objects" => Component::Objects(amount()?),
        "camera" => {
            only("pose")?;
            Component::Camera(level(20)?)
        }
        "noise" => {
            let k = match variant {
                "gaussian" => NoiseKind::Gaussian,
                "saltpepper" | "salt-and-pepper" => NoiseKind::SaltPepper,
                "blur" => NoiseKind::Blur,
                "jpeg" => NoiseKind::Jpeg,
                v => return Err(format!("unknown noise `{v}` in `{token}`")),
            };
            Component::Noise(k, level(5)?)
        }
        "robot" => {
            only("joints")?;
            Component::Robot(level(5)?)
        }
        "layout" => {
            only("range")?;
            Component::Layout(level(5)?)
        }
        "language" => {
            only("paraphrase")?;
            Component::Language(level(3)?)
        }
        k => return Err(format!("unknown shift kind `{k}` in `{token}`")),
    })
}

impl std::str::FromStr for Shift {
    type Err = EnvError;
    fn from_str(s: &str) -> Result<Self, EnvError> {
        let bad = |why: String| EnvError::Invalid {
            what: "shift",
            value: s.to_string(),
            message: format!("{why}; {SHIFT_HELP}"),
        };
        if matches!(s, "none" | "id") {
            return Ok(Shift::None);
        }
        let parts = s
            .split('+')
            .map(|t| {
                if t.is_empty() {
                    Err("an empty component".to_string())
                } else {
                    parse_component(t)
                }
            })
            .collect::<Result<Vec<_>, _>>()
            .map_err(bad)?;
        Shift::from_components(&parts).map_err(bad)
    }
}

impl Serialize for Shift {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> Deserialize<'de> for Shift {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_shift_round_trips_through_its_name() {
        for s in std::iter::once(Shift::None).chain(Shift::OOD) {
            assert_eq!(s.to_string().parse::<Shift>().unwrap(), s);
        }
        assert_eq!(
            "distractors:hard"
                .parse::<Shift>()
                .unwrap()
                .distractor_count(),
            10
        );
    }

    #[test]
    fn unknown_levels_are_rejected_with_the_choices() {
        let e = "lighting:purple".parse::<Shift>().unwrap_err().to_string();
        assert!(e.contains("lighting:dark|bright|coloured|side"), "{e}");
        assert!("distractors".parse::<Shift>().is_err());
        assert!("texture:wood".parse::<Shift>().is_err());
    }
}
