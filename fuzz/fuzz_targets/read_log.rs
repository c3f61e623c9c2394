//! A whole MCAP file from arbitrary bytes: opened as an RGB-D log and read.
#![no_main]

use libfuzzer_sys::fuzz_target;
use semlaps_core::io::mcap::{RgbdLog, RgbdOptions};

fuzz_target!(|data: &[u8]| {
    let path = std::env::temp_dir().join(format!("semlaps-fuzz-{}.mcap", std::process::id()));
    std::fs::write(&path, data).expect("temp file");
    if let Ok(mut log) = RgbdLog::open(&path, &RgbdOptions::default()) {
        for i in 0..log.len().min(3) {
            let _ = log.frame(i);
        }
    }
});
