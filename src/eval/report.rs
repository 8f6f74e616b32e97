//! Discovery results as JSON (`storm eval-masks --out`, later `storm discover`) and as a Markdown
//! table in the layout of the paper's Table I (mBO^i, mBO^c, FG-ARI in percent).

use std::path::Path;

use std::borrow::Cow;

use serde::{Deserialize, Serialize};

use super::metrics::{ImageScores, MetricAccumulator, MetricConfig, MetricSummary};
use super::MetricError;

/// Per-image values, one entry per image in input order; `null` where the image does not count.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PerImage {
    /// The dataset's id of each image (`storm discover`), so a value can be traced to its file.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub image_id: Option<Vec<String>>,
    pub fg_ari: Vec<Option<f64>>,
    pub mbo_instance: Vec<Option<f64>>,
    pub mbo_class: Vec<Option<f64>>,
    pub corloc: Vec<Option<bool>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub binding_hits: Option<Vec<Option<[u64; 2]>>>,
    pub n_objects: Vec<usize>,
}

/// The JSON written by `storm eval-masks`: dataset values at the top (fractions in [0, 1], as
/// OCLF's `compute` returns them), counts, the protocol switches, and per-image values.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct MetricsReport {
    pub fg_ari: Option<f64>,
    pub mbo_instance: Option<f64>,
    pub mbo_class: Option<f64>,
    pub corloc: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub binding_hits: Option<f64>,
    pub counts: Counts,
    pub config: MetricConfig,
    pub protocol: Cow<'static, str>,
    pub per_image: PerImage,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Counts {
    pub images: usize,
    pub images_fg_ari: usize,
    pub images_mbo_instance: usize,
    pub images_mbo_class: usize,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub conditioned_slots: Option<u64>,
}

pub const PROTOCOL: &str = "OCLF: bilinear upsampling (align_corners=false) of the soft masks to the GT size, argmax over \
slots (ties: lowest index); FG-ARI on instance masks without overlap and void pixels, pixels without GT not counted, 1.0 \
when the denominator is 0; mBO^i: per GT instance the best IoU over slots, mean per image, images without GT skipped; \
mBO^c: the same on class masks (highest class id wins overlaps), void pixels dropped; CorLoc: images whose best IoU \
exceeds the threshold, over the images with GT; dataset values are means over images";

impl MetricsReport {
    pub fn new(acc: &MetricAccumulator) -> Self {
        let s: MetricSummary = acc.summary();
        let images: &[ImageScores] = acc.images();
        let has_binding = images.iter().any(|i| i.binding.is_some());
        Self {
            fg_ari: s.fg_ari,
            mbo_instance: s.mbo_instance,
            mbo_class: s.mbo_class,
            corloc: s.corloc,
            binding_hits: s.binding_hits,
            counts: Counts {
                images: s.images,
                images_fg_ari: s.images_fg_ari,
                images_mbo_instance: s.images_mbo_instance,
                images_mbo_class: s.images_mbo_class,
                conditioned_slots: has_binding.then_some(s.conditioned_slots),
            },
            config: *acc.config(),
            protocol: Cow::Borrowed(PROTOCOL),
            per_image: PerImage {
                image_id: None,
                fg_ari: images.iter().map(|i| i.fg_ari).collect(),
                mbo_instance: images.iter().map(|i| i.mbo_instance).collect(),
                mbo_class: images.iter().map(|i| i.mbo_class).collect(),
                corloc: images.iter().map(|i| i.corloc).collect(),
                binding_hits: has_binding.then(|| {
                    images
                        .iter()
                        .map(|i| i.binding.map(|(h, t)| [h, t]))
                        .collect()
                }),
                n_objects: images.iter().map(|i| i.n_objects).collect(),
            },
        }
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("report serialises")
    }

    /// Write the JSON atomically (a reader never sees half a report).
    pub fn write_json(&self, path: &Path) -> Result<(), MetricError> {
        crate::util::fs::atomic_write(path, self.to_json().as_bytes()).map_err(|source| {
            MetricError::Write {
                path: path.to_path_buf(),
                source,
            }
        })
    }

    /// A Markdown table laid out like the paper's Table I (percent, one decimal), with CorLoc and,
    /// when scored, binding hits appended; `model` names the row.
    pub fn markdown(&self, model: &str) -> String {
        let pct = |v: Option<f64>| v.map_or("–".to_string(), |v| format!("{:.1}", 100.0 * v));
        let mut head = "| Model | mBO^i | mBO^c | FG-ARI | CorLoc |".to_string();
        let mut rule = "|---|---|---|---|---|".to_string();
        let mut row = format!(
            "| {model} | {} | {} | {} | {} |",
            pct(self.mbo_instance),
            pct(self.mbo_class),
            pct(self.fg_ari),
            pct(self.corloc)
        );
        if self.counts.conditioned_slots.is_some() {
            head.push_str(" Binding hits |");
            rule.push_str("---|");
            row.push_str(&format!(" {} |", pct(self.binding_hits)));
        }
        let c = &self.counts;
        format!(
            "{head}\n{rule}\n{row}\n\nValues in percent (the JSON has fractions). {} images; FG-ARI over {}, mBO^i and CorLoc over {}, mBO^c over {}{}.\n",
            c.images,
            c.images_fg_ari,
            c.images_mbo_instance,
            c.images_mbo_class,
            match self.config.ari_min_objects {
                0 => String::new(),
                n => format!(" (FG-ARI only on images with >= {n} objects, CTRL-O's variant)"),
            }
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::{GtMasks, SoftMasks};

    #[test]
    fn table_and_json_carry_the_numbers() {
        // One 1x2 image, one object on both pixels, both in slot 0: everything is 1.
        let pred = [1.0, 1.0, 0.0, 0.0];
        let p = SoftMasks::new("pred_masks", &pred, &[1, 2, 1, 2]).unwrap();
        let g = GtMasks::new(&[1, 1], &[1, 1, 1, 2], &[4], &[1, 1], None).unwrap();
        let mut acc = MetricAccumulator::new(MetricConfig::default());
        acc.update(&p, &g).unwrap();
        let r = MetricsReport::new(&acc);
        let md = r.markdown("STORM");
        assert!(
            md.contains("| STORM | 100.0 | 100.0 | 100.0 | 100.0 |"),
            "{md}"
        );
        let v: serde_json::Value = serde_json::from_str(&r.to_json()).unwrap();
        assert_eq!(v["fg_ari"], 1.0);
        assert_eq!(v["per_image"]["mbo_class"][0], 1.0);
        assert!(v.get("binding_hits").is_none());
    }
}
