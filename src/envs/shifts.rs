//! Visual out-of-distribution shifts (paper §IV: new distractors, lighting, textures), applied at
//! reset from an RNG seeded by the episode seed; the recipes are in `python/storm_envs/shifts.py`
//! (docs/simulators.md#visual-shifts). Written as `none`, `lighting:dark|bright|coloured|side`,
//! `texture`, `distractors:easy|medium|hard` (1, 3 and 10 extra objects).

use serde::{Deserialize, Serialize};

use super::EnvError;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Shift {
    None,
    Lighting(LightingLevel),
    Texture,
    Distractors(DistractorLevel),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum LightingLevel {
    Dark,
    Bright,
    Coloured,
    Side,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum DistractorLevel {
    Easy,
    Medium,
    Hard,
}

impl Shift {
    /// Every shift other than `none`, for sweeps and tests.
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

    /// (kind, level) as the Python side takes them.
    pub fn parts(&self) -> (&'static str, &'static str) {
        match self {
            Shift::None => ("none", ""),
            Shift::Lighting(l) => (
                "lighting",
                match l {
                    LightingLevel::Dark => "dark",
                    LightingLevel::Bright => "bright",
                    LightingLevel::Coloured => "coloured",
                    LightingLevel::Side => "side",
                },
            ),
            Shift::Texture => ("texture", ""),
            Shift::Distractors(d) => (
                "distractors",
                match d {
                    DistractorLevel::Easy => "easy",
                    DistractorLevel::Medium => "medium",
                    DistractorLevel::Hard => "hard",
                },
            ),
        }
    }

    /// Number of extra objects a distractor shift adds (0 for the others).
    pub fn distractor_count(&self) -> usize {
        match self {
            Shift::Distractors(DistractorLevel::Easy) => 1,
            Shift::Distractors(DistractorLevel::Medium) => 3,
            Shift::Distractors(DistractorLevel::Hard) => 10,
            _ => 0,
        }
    }
}

impl std::fmt::Display for Shift {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.parts() {
            (kind, "") => write!(f, "{kind}"),
            (kind, level) => write!(f, "{kind}:{level}"),
        }
    }
}

const SHIFT_HELP: &str =
    "expected none, lighting:dark|bright|coloured|side, texture, distractors:easy|medium|hard";

impl std::str::FromStr for Shift {
    type Err = EnvError;
    fn from_str(s: &str) -> Result<Self, EnvError> {
        let (kind, level) = s.split_once(':').unwrap_or((s, ""));
        let bad = || EnvError::Invalid {
            what: "shift",
            value: s.to_string(),
            message: SHIFT_HELP.into(),
        };
        Ok(match (kind, level) {
            ("none" | "id", "") => Shift::None,
            ("texture", "") => Shift::Texture,
            ("lighting", l) => Shift::Lighting(match l {
                "dark" => LightingLevel::Dark,
                "bright" => LightingLevel::Bright,
                "coloured" | "colored" => LightingLevel::Coloured,
                "side" => LightingLevel::Side,
                _ => return Err(bad()),
            }),
            ("distractors", l) => Shift::Distractors(match l {
                "easy" => DistractorLevel::Easy,
                "medium" => DistractorLevel::Medium,
                "hard" => DistractorLevel::Hard,
                _ => return Err(bad()),
            }),
            _ => return Err(bad()),
        })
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
