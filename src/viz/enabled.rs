//! The rerun side of [`super::Recorder`] (built with `--features rerun`, rerun 0.36.3).

use std::path::Path;

use super::VizError;

pub(super) struct Inner {
    rec: rerun::RecordingStream,
}

fn e(x: impl std::fmt::Display) -> VizError {
    VizError::Rerun(x.to_string())
}

impl Inner {
    pub(super) fn new(path: &Path, app: &str) -> Result<Self, VizError> {
        // The recording usually lives in the run folder, which may not exist yet.
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir)
                .map_err(|err| VizError::Rerun(format!("{}: {err}", dir.display())))?;
        }
        // rerun wants a valid application id; a bad one is reported, not replaced.
        let app = rerun::ApplicationId::try_new(app).map_err(e)?;
        let rec = rerun::RecordingStreamBuilder::new(app)
            .save(path)
            .map_err(e)?;
        Ok(Self { rec })
    }

    pub(super) fn scalar(&self, entity: &str, step: u64, value: f64) -> Result<(), VizError> {
        self.rec.set_time_sequence("step", step as i64);
        self.rec
            .log(entity, &rerun::Scalars::single(value))
            .map_err(e)
    }

    pub(super) fn image(
        &self,
        entity: &str,
        step: u64,
        rgb: &[u8],
        h: usize,
        w: usize,
    ) -> Result<(), VizError> {
        self.rec.set_time_sequence("step", step as i64);
        let img = rerun::Image::from_rgb24(rgb.to_vec(), [w as u32, h as u32]);
        self.rec.log(entity, &img).map_err(e)
    }

    pub(super) fn labels(
        &self,
        entity: &str,
        step: u64,
        labels: &[u8],
        h: usize,
        w: usize,
    ) -> Result<(), VizError> {
        self.rec.set_time_sequence("step", step as i64);
        let data = rerun::datatypes::TensorData::new(
            vec![h as u64, w as u64],
            rerun::datatypes::TensorBuffer::U8(labels.to_vec().into()),
        );
        let seg = rerun::SegmentationImage::try_from(data).map_err(e)?;
        self.rec.log(entity, &seg).map_err(e)
    }

    pub(super) fn legend(&self, entity: &str, labels: &[String]) -> Result<(), VizError> {
        let classes: Vec<rerun::datatypes::ClassDescriptionMapElem> = labels
            .iter()
            .enumerate()
            .map(|(k, l)| (k as u16, l.as_str()).into())
            .collect();
        self.rec
            .log_static(entity, &rerun::AnnotationContext::new(classes))
            .map_err(e)
    }

    pub(super) fn flush(&self) -> Result<(), VizError> {
        self.rec.flush_blocking().map_err(e)
    }
}
