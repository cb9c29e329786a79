//! Prints, for each CT given, what the ascending-aorta finder sees and where the blood-pool
//! atlas centres the crop (JSON lines), for measuring the locators on a cohort:
//! `cargo run --release --example find_aorta -- ATLAS.nii.gz CT...`.

use tavr_volume::aorta::{AortaParams, find};
use tavr_volume::crop::AutoCentreParams;
use tavr_volume::locator::{AtlasRef, BloodAtlas};
use tavr_volume::{ReadOptions, read_volume};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let atlas_path = args.next().ok_or("usage: find_aorta ATLAS CT...")?;
    let atlas = BloodAtlas::read(&AtlasRef::of(std::path::Path::new(&atlas_path))?)?;
    for ct in args {
        let vol = read_volume(&ct, &ReadOptions::default())?;
        let t = std::time::Instant::now();
        let f = find(&vol, &AortaParams::default())?;
        let find_s = t.elapsed().as_secs_f64();
        let m = atlas.locate(&vol, &AutoCentreParams::default())?;
        println!(
            "{}",
            serde_json::json!({"ct": ct, "aorta": f, "atlas_centre": m.centre, "find_s": find_s})
        );
    }
    Ok(())
}
