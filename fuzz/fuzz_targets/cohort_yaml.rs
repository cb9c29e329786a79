//! The cohort loader (`pipeline::cohort::parse`, YAML → validated `Cohort` against the product
//! stage registry) on arbitrary text: an error with a position, never a panic.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else { return };
    let reg = pipeline::stages::registry();
    if let Ok(c) = pipeline::cohort::parse(text, std::path::Path::new("/fuzz/cohort.yaml"), reg) {
        // What `run` does next with a parsed cohort: per-study stage options.
        for s in &c.studies {
            for st in reg.ids() {
                let _ = c.options_for(s, st);
            }
        }
    }
});
