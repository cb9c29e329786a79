//! NIfTI-1 reading of arbitrary bytes: header validation (`read_header`) and the full reader
//! (`read_volume`, gzip included) must return an error, never panic, abort or allocate past
//! the cap. `read_volume` turns its own panics into `ReadError::Panicked`; that is a bug here.
#![no_main]

use std::io::Write;

use libfuzzer_sys::fuzz_target;
use tavr_volume::{ReadError, ReadOptions};

fuzz_target!(|data: &[u8]| {
    // The readers take paths; one temp file per process, rewritten per input (tmpfs if /dev/shm).
    thread_local! {
        static FILE: tempfile::NamedTempFile = tempfile::Builder::new()
            .suffix(".nii")
            .tempfile_in(if std::path::Path::new("/dev/shm").is_dir() { "/dev/shm" } else { "/tmp" })
            .expect("temp file");
    }
    FILE.with(|f| {
        let mut h = f.reopen().expect("reopen");
        h.set_len(0).expect("truncate");
        h.write_all(data).expect("write");
        drop(h);
        // A small cap keeps libFuzzer's RSS limit meaningful: 64 MiB decoded at most.
        let opts = ReadOptions { max_bytes: 64 << 20, digest: true, ..ReadOptions::default() };
        let _ = tavr_volume::read_header(f.path(), &opts);
        if let Err(ReadError::Panicked { message, .. }) = tavr_volume::read_volume(f.path(), &opts) {
            panic!("read_volume panicked: {message}");
        }
    });
});
