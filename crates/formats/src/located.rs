//! Parsing JSON files so that a bad value is reported by file, record and field.
//!
//! The fast path is plain typed deserialisation. Only when it fails is the input read again
//! through `serde_path_to_error`, whose path (`annotations[12].bbox[1]`) a per-format
//! function turns into a record and a field, so good files pay nothing for the messages.

use serde::de::DeserializeOwned;
use thiserror::Error;

/// An error in a dataset file, naming where it is.
#[derive(Debug, Error, Clone, PartialEq)]
#[error("{file}: {record}: field `{field}`: {message}")]
pub struct RecordError {
    pub file: String,
    /// e.g. `annotation 123`, `image 42`, `prediction entry 7`, or `top level`.
    pub record: String,
    pub field: String,
    pub message: String,
}

/// Why a file could not be read.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum FileError {
    #[error("{file}: not valid JSON: {message}")]
    Json { file: String, message: String },
    #[error(transparent)]
    Record(#[from] RecordError),
}

/// Splits `head[index].rest` into its parts; `None` for a path without an index.
pub(crate) fn split_indexed(path: &str) -> Option<(&str, &str, &str)> {
    let (head, rest) = path.split_once('[')?;
    let (index, tail) = rest.split_once(']')?;
    Some((head, index, tail.trim_start_matches('.')))
}

/// `(record, field)` for paths into a top-level array of `kind` records.
pub(crate) fn describe_entry(kind: &str, path: &str) -> (String, String) {
    match split_indexed(path) {
        Some((_, index, field)) => (format!("{kind} entry {index}"), field.to_string()),
        None => ("top level".into(), path.to_string()),
    }
}

/// `(record, field)` for paths into an object holding arrays (`images[3].width`).
pub(crate) fn describe_member(path: &str) -> (String, String) {
    match split_indexed(path) {
        Some((head, index, field)) => (format!("{head} entry {index}"), field.to_string()),
        None => ("top level".into(), path.to_string()),
    }
}

/// Deserialises `bytes`; on failure, locates the bad value with `describe(path)`.
pub(crate) fn parse_located<T: DeserializeOwned>(
    file: &str,
    bytes: &[u8],
    describe: impl Fn(&str) -> (String, String),
) -> Result<T, FileError> {
    match serde_json::from_slice(bytes) {
        Ok(v) => Ok(v),
        Err(first) => {
            let mut de = serde_json::Deserializer::from_slice(bytes);
            match serde_path_to_error::deserialize::<_, T>(&mut de) {
                Err(e) if e.inner().is_data() => {
                    let (record, field) = describe(&e.path().to_string());
                    let field = if field.is_empty() {
                        "(the record)".to_string()
                    } else {
                        field
                    };
                    Err(RecordError {
                        file: file.to_string(),
                        record,
                        field,
                        message: e.inner().to_string(),
                    }
                    .into())
                }
                _ => Err(FileError::Json {
                    file: file.to_string(),
                    message: first.to_string(),
                }),
            }
        }
    }
}
