//! The golden files of `tests/golden/` as the unit tests read them (`training/golden.py`
//! writes them, `training/export.py` is its command line).

/// The golden file `name` of `tests/golden/`.
pub fn read(name: &str) -> serde_json::Value {
    let path = format!("{}/tests/golden/{name}", env!("CARGO_MANIFEST_DIR"));
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// A JSON array of numbers, or of rows of numbers, flattened row by row.
pub fn numbers(value: &serde_json::Value) -> Vec<f64> {
    let flat = value.as_array().unwrap().iter();
    flat.flat_map(|v| match v.as_array() {
        Some(row) => row.iter().map(|x| x.as_f64().unwrap()).collect(),
        None => vec![v.as_f64().unwrap()],
    })
    .collect()
}
