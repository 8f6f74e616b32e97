//! The parquet tables of a LeRobot dataset, read and written through arrow-rs (`parquet`'s arrow
//! reader and `ArrowWriter`): the columns LeRobot uses, as plain vectors.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Float64Type, Int32Type, Int64Type};
use arrow_array::{Array, ArrayRef, RecordBatch};
use arrow_schema::{DataType, Schema};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ArrowWriter;

use super::LerobotError;

/// Every row of one parquet file, column by column (batches kept as read).
pub struct Table {
    pub path: PathBuf,
    batches: Vec<RecordBatch>,
    pub rows: usize,
}

impl Table {
    pub fn read(path: &Path) -> Result<Self, LerobotError> {
        let pq = |e: &dyn std::fmt::Display| LerobotError::Parquet {
            path: path.into(),
            message: e.to_string(),
        };
        let file = std::fs::File::open(path).map_err(|source| LerobotError::Io {
            path: path.into(),
            source,
        })?;
        let reader = ParquetRecordBatchReaderBuilder::try_new(file)
            .map_err(|e| pq(&e))?
            .build()
            .map_err(|e| pq(&e))?;
        let batches = reader.collect::<Result<Vec<_>, _>>().map_err(|e| pq(&e))?;
        let rows = batches.iter().map(|b| b.num_rows()).sum();
        Ok(Self {
            path: path.into(),
            batches,
            rows,
        })
    }

    pub fn has(&self, name: &str) -> bool {
        self.batches
            .first()
            .is_some_and(|b| b.schema().column_with_name(name).is_some())
    }

    pub fn column_names(&self) -> Vec<String> {
        self.batches
            .first()
            .map(|b| {
                b.schema()
                    .fields()
                    .iter()
                    .map(|f| f.name().clone())
                    .collect()
            })
            .unwrap_or_default()
    }

    fn missing(&self, name: &str) -> LerobotError {
        LerobotError::MissingKey {
            path: self.path.clone(),
            key: format!("column `{name}`"),
        }
    }

    fn bad(&self, name: &str, ty: &DataType) -> LerobotError {
        LerobotError::Format {
            path: self.path.clone(),
            message: format!("column `{name}` has type {ty}, which LeRobot does not write there"),
        }
    }

    fn chunks(&self, name: &str) -> Result<Vec<ArrayRef>, LerobotError> {
        if self.batches.is_empty() {
            return Ok(Vec::new());
        }
        self.batches
            .iter()
            .map(|b| {
                b.column_by_name(name)
                    .cloned()
                    .ok_or_else(|| self.missing(name))
            })
            .collect()
    }

    /// An integer column (int64 as LeRobot writes, int32 accepted).
    pub fn ints(&self, name: &str) -> Result<Vec<i64>, LerobotError> {
        let mut out = Vec::with_capacity(self.rows);
        for a in self.chunks(name)? {
            match a.data_type() {
                DataType::Int64 => {
                    out.extend(a.as_primitive::<Int64Type>().iter().map(|v| v.unwrap_or(0)))
                }
                DataType::Int32 => out.extend(
                    a.as_primitive::<Int32Type>()
                        .iter()
                        .map(|v| v.unwrap_or(0) as i64),
                ),
                t => return Err(self.bad(name, t)),
            }
        }
        Ok(out)
    }

    /// A float column (float32 or float64), as f64 (exact for both).
    pub fn floats(&self, name: &str) -> Result<Vec<f64>, LerobotError> {
        let mut out = Vec::with_capacity(self.rows);
        for a in self.chunks(name)? {
            push_floats(&mut out, &a).ok_or_else(|| self.bad(name, a.data_type()))?;
        }
        Ok(out)
    }

    /// A boolean-or-number column as f64 (`next.success`, `next.done`).
    pub fn flags(&self, name: &str) -> Result<Vec<bool>, LerobotError> {
        let mut out = Vec::with_capacity(self.rows);
        for a in self.chunks(name)? {
            match a.data_type() {
                DataType::Boolean => out.extend(a.as_boolean().iter().map(|v| v.unwrap_or(false))),
                _ => {
                    let mut f = Vec::new();
                    push_floats(&mut f, &a)
                        .or_else(|| {
                            (a.data_type() == &DataType::Int64).then(|| {
                                f.extend(
                                    a.as_primitive::<Int64Type>()
                                        .iter()
                                        .map(|v| v.unwrap_or(0) as f64),
                                )
                            })
                        })
                        .ok_or_else(|| self.bad(name, a.data_type()))?;
                    out.extend(f.into_iter().map(|v| v != 0.0));
                }
            }
        }
        Ok(out)
    }

    /// A vector column (fixed-size or variable list of floats, or a scalar float column as
    /// width 1): the values row-major and the widths of each row.
    pub fn vectors(&self, name: &str) -> Result<(Vec<f64>, Vec<usize>), LerobotError> {
        let mut values = Vec::new();
        let mut widths = Vec::with_capacity(self.rows);
        for a in self.chunks(name)? {
            match a.data_type() {
                DataType::FixedSizeList(_, n) => {
                    let l = a.as_fixed_size_list();
                    for i in 0..l.len() {
                        push_floats(&mut values, &l.value(i))
                            .ok_or_else(|| self.bad(name, a.data_type()))?;
                        widths.push(*n as usize);
                    }
                }
                DataType::List(_) => {
                    let l = a.as_list::<i32>();
                    for i in 0..l.len() {
                        let before = values.len();
                        push_floats(&mut values, &l.value(i))
                            .ok_or_else(|| self.bad(name, a.data_type()))?;
                        widths.push(values.len() - before);
                    }
                }
                DataType::LargeList(_) => {
                    let l = a.as_list::<i64>();
                    for i in 0..l.len() {
                        let before = values.len();
                        push_floats(&mut values, &l.value(i))
                            .ok_or_else(|| self.bad(name, a.data_type()))?;
                        widths.push(values.len() - before);
                    }
                }
                _ => {
                    push_floats(&mut values, &a).ok_or_else(|| self.bad(name, a.data_type()))?;
                    widths.extend(std::iter::repeat_n(1, a.len()));
                }
            }
        }
        Ok((values, widths))
    }

    /// A string column.
    pub fn strings(&self, name: &str) -> Result<Vec<String>, LerobotError> {
        let mut out = Vec::with_capacity(self.rows);
        for a in self.chunks(name)? {
            out.extend(strings_of(&a).ok_or_else(|| self.bad(name, a.data_type()))?);
        }
        Ok(out)
    }

    /// A list-of-strings column (`tasks` of the episodes table).
    pub fn string_lists(&self, name: &str) -> Result<Vec<Vec<String>>, LerobotError> {
        let mut out = Vec::with_capacity(self.rows);
        for a in self.chunks(name)? {
            match a.data_type() {
                DataType::List(_) => {
                    let l = a.as_list::<i32>();
                    for i in 0..l.len() {
                        out.push(
                            strings_of(&l.value(i)).ok_or_else(|| self.bad(name, a.data_type()))?,
                        );
                    }
                }
                DataType::LargeList(_) => {
                    let l = a.as_list::<i64>();
                    for i in 0..l.len() {
                        out.push(
                            strings_of(&l.value(i)).ok_or_else(|| self.bad(name, a.data_type()))?,
                        );
                    }
                }
                t => return Err(self.bad(name, t)),
            }
        }
        Ok(out)
    }

    /// An image column as the `datasets.Image` feature stores it: a struct whose `bytes` field
    /// holds the encoded file (PNG as LeRobot writes it).
    pub fn image_bytes(&self, name: &str) -> Result<Vec<Vec<u8>>, LerobotError> {
        let mut out = Vec::with_capacity(self.rows);
        for a in self.chunks(name)? {
            let DataType::Struct(_) = a.data_type() else {
                return Err(self.bad(name, a.data_type()));
            };
            let s = a.as_struct();
            let bytes = s
                .column_by_name("bytes")
                .ok_or_else(|| self.missing(&format!("{name}.bytes")))?;
            match bytes.data_type() {
                DataType::Binary => out.extend(
                    bytes
                        .as_binary::<i32>()
                        .iter()
                        .map(|b| b.unwrap_or(&[]).to_vec()),
                ),
                DataType::LargeBinary => out.extend(
                    bytes
                        .as_binary::<i64>()
                        .iter()
                        .map(|b| b.unwrap_or(&[]).to_vec()),
                ),
                t => return Err(self.bad(name, t)),
            }
        }
        Ok(out)
    }
}

fn push_floats(out: &mut Vec<f64>, a: &ArrayRef) -> Option<()> {
    match a.data_type() {
        DataType::Float32 => out.extend(
            a.as_primitive::<Float32Type>()
                .iter()
                .map(|v| v.unwrap_or(f32::NAN) as f64),
        ),
        DataType::Float64 => out.extend(
            a.as_primitive::<Float64Type>()
                .iter()
                .map(|v| v.unwrap_or(f64::NAN)),
        ),
        _ => return None,
    }
    Some(())
}

fn strings_of(a: &ArrayRef) -> Option<Vec<String>> {
    match a.data_type() {
        DataType::Utf8 => Some(
            a.as_string::<i32>()
                .iter()
                .map(|s| s.unwrap_or("").to_string())
                .collect(),
        ),
        DataType::LargeUtf8 => Some(
            a.as_string::<i64>()
                .iter()
                .map(|s| s.unwrap_or("").to_string())
                .collect(),
        ),
        DataType::Utf8View => Some(
            a.as_string_view()
                .iter()
                .map(|s| s.unwrap_or("").to_string())
                .collect(),
        ),
        _ => None,
    }
}

/// Write `columns` (equal lengths) as one parquet file at `path`, atomically, snappy-compressed as
/// LeRobot's own writer does; `metadata` goes into the arrow schema's key-value metadata (pandas'
/// index description for `meta/tasks.parquet`).
pub fn write(
    path: &Path,
    columns: Vec<(String, ArrayRef)>,
    metadata: HashMap<String, String>,
) -> Result<(), LerobotError> {
    let pq = |e: &dyn std::fmt::Display| LerobotError::Parquet {
        path: path.into(),
        message: e.to_string(),
    };
    let fields: Vec<arrow_schema::Field> = columns
        .iter()
        .map(|(n, a)| arrow_schema::Field::new(n, a.data_type().clone(), a.null_count() > 0))
        .collect();
    let schema = Arc::new(Schema::new_with_metadata(fields, metadata));
    let batch = RecordBatch::try_new(
        schema.clone(),
        columns.into_iter().map(|(_, a)| a).collect(),
    )
    .map_err(|e| pq(&e))?;
    let props = parquet::file::properties::WriterProperties::builder()
        .set_compression(parquet::basic::Compression::SNAPPY)
        .build();
    let mut bytes = Vec::new();
    {
        let mut w = ArrowWriter::try_new(&mut bytes, schema, Some(props)).map_err(|e| pq(&e))?;
        w.write(&batch).map_err(|e| pq(&e))?;
        w.close().map_err(|e| pq(&e))?;
    }
    crate::util::fs::atomic_write(path, &bytes).map_err(|source| LerobotError::Io {
        path: path.into(),
        source,
    })
}
