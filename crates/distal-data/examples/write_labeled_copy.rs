//! Copy a LeRobot dataset with distal's per-frame results added, both
//! ways, for `tools/fixtures/gen_lerobot_video.py check-columns DIR`:
//!
//! - `DIR/dataset`: a copy with `complementary_info.{value,advantage,label}_distal`
//!   columns (Evo-RL naming);
//! - `DIR/sidecar`: a copy with `meta/distal_distal.parquet`;
//! - `DIR/expected.json`: the values.
//!
//! Run: `cargo run -p distal-data --release --example write_labeled_copy -- SRC DIR`

use distal_data::{
    ColumnNaming, Dataset, TableColumn, write_copy_with_columns, write_copy_with_sidecar,
};
use serde_json::json;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let usage = "usage: write_labeled_copy SRC DIR";
    let src = Dataset::open(args.next().ok_or(usage)?)?;
    let dir = std::path::PathBuf::from(args.next().ok_or(usage)?);
    std::fs::create_dir_all(&dir)?;
    let n = src.num_frames();
    let value: Vec<f64> = (0..n).map(|i| -(i as f64) / n as f64).collect();
    let advantage: Vec<f64> = (0..n).map(|i| ((i * 7) % 5) as f64 * 0.25 - 0.5).collect();
    let label: Vec<bool> = advantage.iter().map(|&a| a > 0.0).collect();
    let cols = [
        ("value", TableColumn::F64(value.clone())),
        ("advantage", TableColumn::F64(advantage.clone())),
        ("label", TableColumn::Bool(label.clone())),
    ];
    let naming = ColumnNaming::EvoRl {
        tag: "distal".into(),
    };
    write_copy_with_columns(&src, &dir.join("dataset"), &cols, &naming)?;
    write_copy_with_sidecar(&src, &dir.join("sidecar"), "distal", &cols)?;
    let exp = json!({
        "source": src.root(),
        "columns": {
            naming.name("value"): value,
            naming.name("advantage"): advantage,
            naming.name("label"): label,
        },
        "sidecar": "meta/distal_distal.parquet",
    });
    std::fs::write(dir.join("expected.json"), exp.to_string())?;
    println!(
        "wrote {} and {}",
        dir.join("dataset").display(),
        dir.join("sidecar").display()
    );
    Ok(())
}
