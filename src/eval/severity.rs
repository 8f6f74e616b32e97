//! The robustness table's grouping: which evaluated settings form a severity curve of one shift
//! kind, in severity order (docs/shifts.md). Pure functions over setting names; the success
//! rates and the paired tests against the baseline row come from the caller.
//!
//! A setting lies on a curve when it has exactly one component and that component has a
//! severity (`camera:pose=5`, `noise:jpeg=2`, `distractors:medium` = 3 objects, `objects=10`).
//! The curve is the component's kind and variant (`camera:pose`, `noise:jpeg`,
//! `lighting:dark`); the named distractor levels share the curve of their counts
//! (`distractors:medium` and `distractors=5` are both on `distractors`). `none` is severity 0
//! of every curve. Composed settings and the one-level kinds (`texture`, the original lighting
//! draws) are on no curve.

use crate::envs::shifts::{Component, Shift};

/// One setting of a curve.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SeverityPoint {
    pub shift: Shift,
    /// 0 for `none`.
    pub severity: u32,
}

/// Success against severity for one shift kind.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SeverityCurve {
    /// `kind:variant`, or the kind alone for distractors and objects.
    pub name: String,
    /// `none` first (when it was evaluated), then by severity; one setting per severity (the
    /// first evaluated wins: `distractors:medium` and `distractors=3` are one setting twice).
    pub points: Vec<SeverityPoint>,
}

/// The curve a setting lies on and its severity, or `None` (see the module doc).
pub fn curve_of(shift: &Shift) -> Option<(String, u32)> {
    let parts = shift.components();
    let [c] = parts.as_slice() else {
        return None;
    };
    let severity = c.severity()?;
    let name = match c {
        Component::Distractors(_) | Component::Objects(_) => c.kind().to_string(),
        _ => format!("{}:{}", c.kind(), c.variant()),
    };
    Some((name, severity))
}

/// The severity curves among `settings` (in the order of the first setting of each), each
/// with at least one shifted point; `none` heads every curve when it is among `settings`.
pub fn severity_curves(settings: &[Shift]) -> Vec<SeverityCurve> {
    let baseline = settings.contains(&Shift::None);
    let mut curves: Vec<SeverityCurve> = Vec::new();
    for s in settings {
        let Some((name, severity)) = curve_of(s) else {
            continue;
        };
        let i = match curves.iter().position(|c| c.name == name) {
            Some(i) => i,
            None => {
                curves.push(SeverityCurve {
                    name,
                    points: Vec::new(),
                });
                curves.len() - 1
            }
        };
        let points = &mut curves[i].points;
        if !points.iter().any(|p| p.severity == severity) {
            points.push(SeverityPoint {
                shift: *s,
                severity,
            });
        }
    }
    for c in &mut curves {
        c.points.sort_by_key(|p| p.severity);
        if baseline {
            c.points.insert(
                0,
                SeverityPoint {
                    shift: Shift::None,
                    severity: 0,
                },
            );
        }
    }
    curves
}

/// The severity table as Markdown: per curve, a header row of severities and one row per
/// model, each cell `cell(model, setting)` (a success rate with its paired test, or `—` where
/// the setting was not evaluated for that model).
pub fn severity_markdown(
    curves: &[SeverityCurve],
    models: &[String],
    mut cell: impl FnMut(&str, Shift) -> String,
) -> String {
    let mut out = String::new();
    for c in curves {
        out.push_str(&format!("\n**{}** (severity)\n\n| model |", c.name));
        for p in &c.points {
            match p.shift {
                Shift::None => out.push_str(" 0 (none) |"),
                _ => out.push_str(&format!(" {} |", p.severity)),
            }
        }
        out.push_str("\n|---|");
        out.push_str(&"---|".repeat(c.points.len()));
        out.push('\n');
        for m in models {
            out.push_str(&format!("| {m} |"));
            for p in &c.points {
                out.push_str(&format!(" {} |", cell(m, p.shift)));
            }
            out.push('\n');
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn s(t: &str) -> Shift {
        t.parse().unwrap()
    }

    #[test]
    fn settings_group_into_curves_ordered_by_severity() {
        let settings: Vec<Shift> = [
            "none",
            "camera:pose=10",
            "noise:jpeg=2",
            "camera:pose=2",
            "distractors:hard",
            "texture",
            "lighting:dark",
            "lighting:dark=3",
            "distractors=3",
            "distractors:medium",
            "camera:pose=2+noise:gaussian=1",
        ]
        .iter()
        .map(|t| s(t))
        .collect();
        let curves = severity_curves(&settings);
        let names: Vec<&str> = curves.iter().map(|c| c.name.as_str()).collect();
        assert_eq!(
            names,
            ["camera:pose", "noise:jpeg", "distractors", "lighting:dark"]
        );
        let sev = |i: usize| -> Vec<u32> { curves[i].points.iter().map(|p| p.severity).collect() };
        assert_eq!(sev(0), [0, 2, 10]);
        assert_eq!(curves[0].points[0].shift, Shift::None);
        assert_eq!(curves[0].points[1].shift, s("camera:pose=2"));
        // distractors=3 came first; distractors:medium (also 3) is the same point.
        assert_eq!(sev(2), [0, 3, 10]);
        assert_eq!(curves[2].points[1].shift, s("distractors=3"));
        assert_eq!(sev(3), [0, 3]);
        assert_eq!(curve_of(&s("texture")), None);
        assert_eq!(curve_of(&s("lighting:side")), None);
        assert_eq!(curve_of(&s("camera:pose=2+noise:gaussian=1")), None);
        assert_eq!(curve_of(&s("objects:hard")), Some(("objects".into(), 10)));
    }

    #[test]
    fn without_none_the_curves_start_at_the_first_severity() {
        let curves = severity_curves(&[s("noise:blur=3"), s("noise:blur=1")]);
        assert_eq!(curves.len(), 1);
        assert_eq!(curves[0].points[0].severity, 1);
        assert!(severity_curves(&[s("none"), s("texture")]).is_empty());
    }

    #[test]
    fn the_markdown_has_one_row_per_model_and_one_column_per_severity() {
        let curves = severity_curves(&[s("none"), s("camera:pose=5"), s("camera:pose=2")]);
        let md = severity_markdown(&curves, &["storm".into(), "dinov2".into()], |m, sh| {
            format!("{m}@{sh}")
        });
        assert!(md.contains("**camera:pose** (severity)"), "{md}");
        assert!(md.contains("| model | 0 (none) | 2 | 5 |"), "{md}");
        assert!(
            md.contains("| dinov2 | dinov2@none | dinov2@camera:pose=2 | dinov2@camera:pose=5 |"),
            "{md}"
        );
    }
}
