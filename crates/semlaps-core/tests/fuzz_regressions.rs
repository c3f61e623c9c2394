//! Inputs the fuzz targets (fuzz/) found: each must give an error, or the frames before
//! the damage with a warning, never a panic.

use semlaps_core::io::mcap::{RgbdLog, RgbdOptions};

#[test]
fn fuzz_found_logs_are_handled_cleanly() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fuzz-inputs");
    let mut seen = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        // channel-string-length.mcap: a Channel record whose topic length is ~2.3 GB; the
        // mcap crate reserves that much before failing (harmless with overcommit).
        // attachment-length.mcap: an Attachment record too short for its own header, on
        // which the mcap crate's record parser panics; the stream skips attachments unparsed.
        let result = std::panic::catch_unwind(|| RgbdLog::open(&path, &RgbdOptions::default()));
        match result {
            Ok(Err(_)) => {}
            Ok(Ok(log)) => assert!(!log.warnings.is_empty(), "{}: read without a warning", path.display()),
            Err(_) => panic!("{}: panicked", path.display()),
        }
        seen += 1;
    }
    assert!(seen >= 2);
}
