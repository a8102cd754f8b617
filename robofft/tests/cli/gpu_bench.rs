//! The benchmarks `scripts/bench_gpu.sh` adds for the GPU (`bench sample`, `bench update`), run on the CPU
//! with the tiny presets: every row the GPU run will print, with the step windows the script matches
//! against its memory log; bad arguments are errors that name them.

use crate::common::{err_of, ok, robofft, usage_err_of};

/// The `@ms START-END` window at the end of a row, START ≤ END.
fn window(line: &str) -> (u128, u128) {
    let w = line.rsplit("@ms ").next().unwrap_or_else(|| panic!("no window in `{line}`"));
    let (a, b) = w.trim().split_once('-').unwrap_or_else(|| panic!("no window in `{line}`"));
    let (a, b) = (a.parse().unwrap(), b.parse().unwrap());
    assert!(a <= b, "{line}");
    (a, b)
}

/// Two presets × two precisions × two batches: a timed row each, per-chunk time = batch time / batch.
#[test]
fn bench_sample_times_every_preset_precision_and_batch() {
    let out = ok(&robofft(&["bench", "sample", "--presets", "tiny,tiny-pi05", "--precision", "f32,bf16-compute", "--batches", "1,3", "--reps", "1"]));
    let rows: Vec<&str> = out.lines().filter(|l| l.contains("@ms ")).collect();
    assert_eq!(rows.len(), 8, "{out}");
    for row in &rows {
        window(row);
        let f: Vec<&str> = row.split_whitespace().collect();
        let (b, per_batch, per_chunk): (f64, f64, f64) = (f[2].parse().unwrap(), f[3].parse().unwrap(), f[4].parse().unwrap());
        // The batch time is printed to 0.01 ms, the per-chunk one to 0.001 ms.
        assert!(per_batch > 0.0 && (per_batch / b - per_chunk).abs() <= 0.006 + 1e-3 * per_batch, "{row}");
    }
    assert!(rows.iter().any(|r| r.contains("tiny-pi05") && r.contains("bf16-compute")), "{out}");
}

/// Expert and LoRA scope, bf16 frozen weights (the default): Flow-SDE and RoboFFT rows per micro-batch, and the
/// largest that ran.
#[test]
fn bench_update_times_robofft_against_flow_sde_per_micro_batch() {
    for scope in ["expert", "lora"] {
        let out = ok(&robofft(&["bench", "update", "--presets", "tiny", "--scope", scope, "--batches", "1,2", "--reps", "1"]));
        assert!(out.contains(&format!("{scope} scope, frozen weights bf16, RoboFFT N_mc=8")), "{out}");
        let rows: Vec<&str> = out.lines().filter(|l| l.contains("@ms ")).collect();
        assert_eq!(rows.len(), 2, "{out}");
        assert!(rows.iter().all(|r| !r.contains("failed")), "{out}");
        assert!(out.contains("largest micro-batch that ran: 2"), "{out}");
    }
}

#[test]
fn bench_sample_and_update_name_bad_arguments() {
    let e = usage_err_of(&robofft(&["bench", "sample", "--presets", "tiny", "--precision", "f16"]));
    assert!(e.contains("invalid value 'f16' for '--precision <PRECISION>'\n  [possible values: f32, bf16, bf16-compute]"), "{e}");
    for (args, want) in [
        (&["bench", "sample", "--presets", "tiny", "--batches", "2,0"][..], "--batches: every batch must be ≥ 1"),
        (&["bench", "update", "--presets", "tiny", "--scope", "vlm"][..], "--scope: `vlm` is not a train scope"),
        (&["bench", "update", "--presets", "tiny", "--precision", "f32,bf16"][..], "one --precision"),
        (&["bench", "update", "--presets", "tiny", "--n-mc", "1,8"][..], "one --n-mc"),
    ] {
        let e = err_of(&robofft(args));
        assert!(e.contains(want), "{args:?}: {e}");
    }
}
