//! Prints, for each CT given, the tubes the ascending-aorta finder sees, the blood-pool
//! atlas's own centre and the guided one (JSON lines), for measuring the locators on a cohort:
//! `cargo run --release --example find_aorta -- ATLAS.nii.gz CT...`.

use tavr_volume::aorta::find;
use tavr_volume::crop::AutoCentreParams;
use tavr_volume::locator::{AtlasRef, BloodAtlas};
use tavr_volume::{ReadOptions, read_volume};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let atlas_path = args.next().ok_or("usage: find_aorta ATLAS CT...")?;
    let atlas = BloodAtlas::read(&AtlasRef::of(std::path::Path::new(&atlas_path))?)?;
    let p = AutoCentreParams::default();
    for ct in args {
        let vol = read_volume(&ct, &ReadOptions::default())?;
        let t = std::time::Instant::now();
        let f = find(&vol, &p.aorta.finder)?;
        let find_s = t.elapsed().as_secs_f64();
        let t = std::time::Instant::now();
        let g = atlas.locate_guided(&vol, &p)?;
        let guided_s = t.elapsed().as_secs_f64();
        println!(
            "{}",
            serde_json::json!({"ct": ct, "tubes": f.tubes, "guided": g,
                               "sections": f.tubes.iter().map(|t| &t.sections).collect::<Vec<_>>(),
                               "find_s": find_s, "guided_s": guided_s})
        );
    }
    Ok(())
}
