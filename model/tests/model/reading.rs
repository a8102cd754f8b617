//! Reading what a checkpoint holds (issue #22): only regular files, at most a stated size; norm stats finite and
//! ordered, checked before they are written as well as when read.

use robofft_model::fsio::read_regular;
use robofft_model::norm_stats::NormStats;
use std::path::Path;

#[test]
fn only_regular_files_of_bounded_size_are_read() {
    let dir = tempfile::tempdir().unwrap();
    let fifo = dir.path().join("fifo");
    assert!(std::process::Command::new("mkfifo").arg(&fifo).status().unwrap().success());
    // Would block forever if it were opened.
    let e = read_regular(&fifo, 10).unwrap_err().to_string();
    assert!(e.contains("a FIFO, not a regular file"), "{e}");
    let e = read_regular(Path::new("/dev/zero"), 10).unwrap_err().to_string();
    assert!(e.contains("a device"), "{e}");
    let link = dir.path().join("zero");
    std::os::unix::fs::symlink("/dev/zero", &link).unwrap();
    assert!(read_regular(&link, 10).unwrap_err().to_string().contains("a device"));
    assert!(read_regular(dir.path(), 10).unwrap_err().to_string().contains("a directory"));
    let f = dir.path().join("f");
    std::fs::write(&f, b"12345").unwrap();
    assert_eq!(read_regular(&f, 5).unwrap(), b"12345");
    let e = read_regular(&f, 4).unwrap_err().to_string();
    assert!(e.contains("5 bytes, more than the 4"), "{e}");
}

#[test]
fn non_finite_or_disordered_norm_stats_are_never_written() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("norm_stats.json");
    let mut ns = NormStats::neutral(2, 3);
    ns.actions.mean[1] = f32::NAN;
    let e = ns.to_openpi_json(&path).unwrap_err().to_string();
    assert!(e.contains("actions.mean[1] = NaN is not a finite number") && e.contains("norm_stats.json"), "{e}");
    assert!(!path.exists(), "nothing written (JSON would get `null`)");
    let mut ns = NormStats::neutral(2, 3);
    ns.state.q99.as_mut().unwrap()[0] = f32::INFINITY;
    assert!(ns.to_openpi_json(&path).unwrap_err().to_string().contains("state.q99[0] = inf"));
    let mut ns = NormStats::neutral(2, 3);
    ns.state.q01.as_mut().unwrap()[1] = 2.0;
    assert!(ns.to_openpi_json(&path).unwrap_err().to_string().contains("state.q01[1] = 2 is above state.q99[1] = 1"));
    NormStats::neutral(2, 3).to_openpi_json(&path).unwrap();
    assert_eq!(NormStats::from_openpi_json(&path).unwrap(), NormStats::neutral(2, 3));
}
