//! Helpers shared by the geometry integration tests.
#![allow(dead_code)]

use std::path::PathBuf;

use la3d_geometry::Point3;
use serde_json::Value;

/// The repository's reference data (`testdata/`, its sources in `testdata/SOURCES.md`).
pub fn test_data() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../testdata")
}

pub fn load_json(name: &str) -> Value {
    let path = test_data().join(name);
    let text = std::fs::read_to_string(&path)
        .unwrap_or_else(|e| panic!("cannot read {}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{} is not JSON: {e}", path.display()))
}

pub fn point(v: &Value) -> Point3<f64> {
    let a = v.as_array().expect("a 3-vector");
    Point3::new(
        a[0].as_f64().expect("number"),
        a[1].as_f64().expect("number"),
        a[2].as_f64().expect("number"),
    )
}

pub fn corners(v: &Value) -> [Point3<f64>; 8] {
    let a = v.as_array().expect("8 corners");
    assert_eq!(a.len(), 8);
    std::array::from_fn(|i| point(&a[i]))
}

pub fn opt_f64(v: &Value, key: &str) -> Option<f64> {
    v.get(key).and_then(Value::as_f64)
}
