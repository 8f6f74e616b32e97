//! The dataset readers feeding the metric engine, as `storm discover` does: VOC void pixels and
//! COCO crowd regions are left out of every metric, and crowds are not objects.

mod common;

use common::fixture;
use storm::data::{Dataset, Format, ImageRecord};
use storm::eval::discovery::{
    gt_image, DiscoveryConfig, DiscoveryReport, EpisodesEntry, EpisodesReport, GtImage, Method,
    Protocol, ProtocolEntry,
};
use storm::eval::{GtMasks, MetricAccumulator, MetricConfig, MetricsReport, SoftMasks};

/// One-hot "soft" masks on the GT grid: pixel p goes to slot `label(p)`.
fn one_hot(gt: &GtImage, k: usize, label: impl Fn(usize) -> usize) -> Vec<f32> {
    let n = gt.height * gt.width;
    let mut m = vec![0f32; k * n];
    for p in 0..n {
        m[label(p) * n + p] = 1.0;
    }
    m
}

/// The GT instance of each pixel (first covering one), if any.
fn instance_of(gt: &GtImage, p: usize) -> Option<usize> {
    let n = gt.height * gt.width;
    (0..gt.classes.len()).find(|&c| gt.instances[c * n + p] != 0)
}

fn score(gt: &GtImage, k: usize, masks: &[f32]) -> storm::eval::ImageScores {
    let c = gt.classes.len();
    let pred = SoftMasks::new("pred_masks", masks, &[1, k, gt.height, gt.width]).unwrap();
    let ig = [1, 1, gt.height, gt.width];
    let g = GtMasks::new(
        &gt.instances,
        &[1, c, gt.height, gt.width],
        &gt.classes,
        &[1, c],
        Some((&gt.ignore, &ig)),
    )
    .unwrap();
    let mut acc = MetricAccumulator::new(MetricConfig::default());
    acc.update(&pred, &g).unwrap();
    acc.images()[0]
}

/// A perfect prediction, with the ignored pixels sent to slot `ignored_slot`: the scores must
/// not depend on where ignored pixels go.
fn check_ignored_pixels_do_not_count(rec: &ImageRecord) -> usize {
    let gt = gt_image(rec, Protocol::Full, 320);
    let c = gt.classes.len();
    let k = c + 2;
    let label = |ignored_slot: usize, p: usize| {
        if gt.ignore[p] != 0 {
            ignored_slot
        } else {
            instance_of(&gt, p).unwrap_or(c)
        }
    };
    let a = score(&gt, k, &one_hot(&gt, k, |p| label(0, p)));
    let b = score(&gt, k, &one_hot(&gt, k, |p| label(k - 1, p)));
    assert_eq!(
        a.fg_ari, b.fg_ari,
        "{}: ignored pixels moved FG-ARI",
        rec.id
    );
    assert_eq!(a.mbo_instance, b.mbo_instance, "{}", rec.id);
    assert_eq!(a.mbo_class, b.mbo_class, "{}", rec.id);
    if a.n_objects > 0 {
        assert_eq!(a.fg_ari, Some(1.0), "{}: a perfect prediction", rec.id);
    }
    a.n_objects
}

#[test]
fn voc_void_pixels_are_ignored() {
    let ds = Dataset::open(Format::Voc, &fixture("voc-mini"), None).unwrap();
    let mut void_images = 0;
    for rec in ds.iter() {
        let rec = rec.unwrap();
        let gt = gt_image(&rec, Protocol::Full, 320);
        assert_eq!(
            gt.ignore.iter().filter(|&&v| v != 0).count(),
            rec.ignore.area()
        );
        void_images += (rec.ignore.area() > 0) as usize;
        let n = check_ignored_pixels_do_not_count(&rec);
        assert_eq!(n, rec.masks.iter().filter(|m| m.area() > 0).count());
    }
    assert!(void_images > 0, "the fixture has void borders");
}

#[test]
fn coco_crowds_are_ignored_and_not_objects() {
    let ds = Dataset::open(Format::Coco, &fixture("coco-mini"), None).unwrap();
    let ann: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(fixture("coco-mini/instances.json")).unwrap(),
    )
    .unwrap();
    let mut crowd_images = 0;
    for rec in ds.iter() {
        let rec = rec.unwrap();
        let id: u64 = rec.id.parse().unwrap();
        let anns: Vec<&serde_json::Value> = ann["annotations"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|a| a["image_id"].as_u64() == Some(id))
            .collect();
        let crowds = anns
            .iter()
            .filter(|a| a["iscrowd"].as_u64() == Some(1))
            .count();
        crowd_images += (crowds > 0) as usize;
        assert_eq!(
            rec.masks.len(),
            anns.len() - crowds,
            "image {id}: crowds are not objects"
        );
        check_ignored_pixels_do_not_count(&rec);
    }
    assert_eq!(crowd_images, 2, "the fixture has two crowd regions");
}

/// A scored 2 × 2 image: slot 0 covers the one object (left column), slot 1 the background; the
/// object's noun conditioned slot 0, so binding hits are counted.
fn scored_accumulator(cfg: MetricConfig) -> MetricAccumulator {
    let pred = [1.0f32, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 1.0];
    let instances = [1u8, 0, 1, 0];
    let classes = [3i64];
    let p = SoftMasks::new("pred_masks", &pred, &[1, 2, 2, 2]).unwrap();
    let g = GtMasks::new(&instances, &[1, 1, 2, 2], &classes, &[1, 1], None)
        .unwrap()
        .with_selected(&[0, -1], &[1, 2])
        .unwrap();
    let mut acc = MetricAccumulator::new(cfg);
    acc.update(&p, &g).unwrap();
    acc
}

fn report(episodes: Option<EpisodesReport>, method: Method) -> DiscoveryReport {
    let config = DiscoveryConfig {
        seed: 7,
        ..DiscoveryConfig::paper()
    };
    let mut metrics = MetricsReport::new(&scored_accumulator(config.metric));
    metrics.per_image.image_id = Some(vec!["img-1".into()]);
    DiscoveryReport {
        metrics,
        precision: "f32".into(),
        discovery: ProtocolEntry {
            description: config.describe(),
            config,
            method: method.entry(),
        },
        episodes,
    }
}

/// `storm discover`'s metrics JSON keeps the fields it had before the report was typed (the metric
/// report at the top, `precision`, `discovery` with the protocol and method; for episodes the
/// robot arm's binding and `episodes`), and reads back to the same report.
#[test]
fn discovery_report_has_the_json_fields_and_round_trips() {
    let r = report(None, Method::Slots);
    let j = serde_json::to_value(&r).unwrap();
    assert_eq!(j["mbo_instance"], 1.0);
    assert_eq!(j["corloc"], 1.0);
    assert_eq!(j["binding_hits"], 1.0);
    assert_eq!(j["counts"]["images"], 1);
    assert_eq!(j["counts"]["conditioned_slots"], 1);
    assert_eq!(j["per_image"]["image_id"][0], "img-1");
    assert!(j["protocol"].as_str().unwrap().starts_with("OCLF"));
    assert_eq!(j["precision"], "f32");
    assert_eq!(j["discovery"]["masks"], "slot-attention");
    assert_eq!(j["discovery"]["protocol"], "full");
    assert_eq!(j["discovery"]["gt_size"], 320);
    assert_eq!(j["discovery"]["condition"], true);
    assert_eq!(j["discovery"]["seed"], 7);
    assert_eq!(j["discovery"]["method"], "slots");
    assert!(j["discovery"]["description"]
        .as_str()
        .unwrap()
        .contains("the paper's Table I protocol"));
    assert!(j.get("episodes").is_none() && j.get("robot_arm_binding_hits").is_none());
    let back: DiscoveryReport = serde_json::from_value(j.clone()).unwrap();
    assert!(back.episodes.is_none());
    assert_eq!(back.scored(), 1);
    assert_eq!(serde_json::to_value(&back).unwrap(), j);
    let md = back.markdown("STORM (run)");
    assert!(md.contains("| STORM (run) | 100.0 |"), "{md}");
    assert!(
        md.ends_with(&format!("\n{}\n", r.discovery.description)),
        "{md}"
    );

    let episodes = EpisodesReport {
        robot_arm_binding_hits: Some(0.5),
        robot_arm_conditioned: Some(2),
        episodes: EpisodesEntry {
            root: "data/eps".into(),
            camera: "corner".into(),
            frame_stride: 10,
            frames: 3,
            nouns: [(
                "pick-place".to_string(),
                vec!["puck".to_string(), "robot arm".to_string()],
            )]
            .into(),
        },
    };
    let r = report(Some(episodes.clone()), Method::Kmeans);
    let j = serde_json::to_value(&r).unwrap();
    assert_eq!(j["robot_arm_binding_hits"], 0.5);
    assert_eq!(j["robot_arm_conditioned"], 2);
    assert_eq!(j["episodes"]["camera"], "corner");
    assert_eq!(j["episodes"]["frames"], 3);
    assert_eq!(j["episodes"]["nouns"]["pick-place"][1], "robot arm");
    assert_eq!(j["discovery"]["method"]["kmeans"]["init"], "k-means++");
    let back: DiscoveryReport = serde_json::from_value(j.clone()).unwrap();
    assert_eq!(back.episodes, Some(episodes));
    assert_eq!(back.discovery.method, Method::Kmeans.entry());
    assert_eq!(back.scored(), 3);
    assert_eq!(serde_json::to_value(&back).unwrap(), j);
    assert!(back
        .markdown("k-means")
        .ends_with("\n\"robot arm\" binding hits: 50.0% of 2 frames\n"));
}
