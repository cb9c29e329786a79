//! `pipeline report` on a small phantom cohort: a good study (with ground truth, so a Chamfer
//! distance), one whose QC gate fails (so `deck` and `fea_check` refuse it) and one with a
//! corrupt CT. The page is opened in headless Chromium, which must load every image.
//!
//! Chromium is the Debian package (`scripts/setup.sh` installs it). Without it the browser
//! check is skipped with a message, except under `CI=true`, where it is required.
//! `PIPELINE_REPORT_SCREENSHOT=<dir>` also writes `report-screenshot.png` and a study's slice
//! picture and 3D snapshot there.

use std::path::{Path, PathBuf};
use std::process::Command;

use super::util::{phantom_cohort, run};

fn chromium() -> Option<PathBuf> {
    let path = std::env::var_os("PATH")?;
    ["chromium", "chromium-browser", "google-chrome"]
        .iter()
        .flat_map(|n| std::env::split_paths(&path).map(move |d| d.join(n)))
        .find(|p| p.is_file())
}

/// Headless Chromium on `page` with extra `args`; returns stdout. Root needs `--no-sandbox`.
fn headless(browser: &Path, profile: &Path, page: &Path, args: &[&str]) -> String {
    let url = format!("file://{}", page.display());
    let out = Command::new("timeout")
        .arg("180")
        .arg(browser)
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--hide-scrollbars",
            "--virtual-time-budget=15000",
        ])
        .arg(format!("--user-data-dir={}", profile.display()))
        .args(args)
        .arg(&url)
        .output()
        .expect("spawn chromium");
    assert!(
        out.status.success(),
        "chromium failed: {}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn attr(dom: &str, name: &str) -> Option<usize> {
    let at = dom.find(&format!("{name}=\""))? + name.len() + 2;
    dom[at..].split('"').next()?.parse().ok()
}

/// The `<section …>` of one study.
fn section<'a>(html: &'a str, id: &str) -> &'a str {
    let start = html
        .find(&format!("id=\"study-{id}\""))
        .unwrap_or_else(|| panic!("no section for {id}"));
    let end = html[start..]
        .find("</section>")
        .map_or(html.len(), |e| start + e);
    &html[html[..start].rfind("<section").unwrap_or(start)..end]
}

#[test]
fn report_flags_failed_studies_and_renders_in_chromium() {
    let dir = tempfile::tempdir().expect("tmp");
    let out = dir.path().join("cohort");
    let cohort = phantom_cohort(&out, 1, 5, &dir.path().join("model"));
    // The same CT under a strict QC threshold: its gate fails, so deck and fea_check refuse it.
    // And a study whose CT is not a NIfTI file.
    std::fs::write(out.join("broken.nii.gz"), b"not a nifti").expect("write");
    let mut text = std::fs::read_to_string(&cohort).expect("read");
    text.push_str("  - id: strict\n    ct: phantom-000/ct.nii.gz\n    stages: { qc: { fail_scaled_jacobian: 0.99 } }\n");
    text.push_str("  - id: broken\n    ct: broken.nii.gz\n");
    std::fs::write(&cohort, text).expect("write");

    let (code, _, err) = run(&["run", cohort.to_str().expect("utf8"), "-q"]);
    assert_eq!(code, 100, "partial run expected\n{err}");
    let (code, stdout, err) = run(&["report", cohort.to_str().expect("utf8")]);
    assert_eq!(code, 0, "{err}");
    // Flagged: every study whose row shows a red ✖ or an amber ⚠ — the two failed ones, and
    // the good one when its own section shows a warning (the untrained test model's mesh may
    // or may not draw one, depending on how far the refinement brings it onto the phantom):
    // the count must agree with the rows.
    let page = out.join("work/runs/latest/report.html");
    let html = std::fs::read_to_string(&page).expect("report.html");
    let amber = usize::from(section(&html, "phantom-000").contains(r#"<li class="warning">"#));
    let n = 2 + amber;
    assert!(
        stdout.contains(&format!("3 studies, {n} flagged")),
        "{stdout}"
    );
    assert!(
        html.contains(&format!("{n} flagged</span> (2 ✖, {amber} ⚠ only)")),
        "{html}"
    );

    // The good study: done, no red flag, six pictures beside the page (seven when calcium was
    // meshed: the calcium view), a Chamfer distance.
    let good = section(&html, "phantom-000");
    assert!(good.contains("class=\"study done\""), "{good}");
    assert!(!good.contains("class=\"error\""), "{good}");
    let files = out.join("work/runs/latest/report_files");
    let ca_view = files.join("phantom-000/calcium.png").is_file();
    assert_eq!(
        good.matches("<img").count(),
        6 + usize::from(ca_view),
        "{good}"
    );
    assert!(good.contains("Chamfer distance to truth: <b>"), "{good}");
    for view in [
        "annulus",
        "commissural",
        "axial",
        "coronal",
        "sagittal",
        "snapshot3d",
    ] {
        assert!(
            files.join(format!("phantom-000/{view}.png")).is_file(),
            "{view}.png"
        );
    }
    // Every cohort figure of the good row is filled in (a renamed JSON field shows as "—").
    let row_at = html.find("<tr class=\"done\">").expect("good row");
    let row = &html[row_at..row_at + html[row_at..].find("</tr>").expect("row end")];
    let cells: Vec<&str> = row.split("<td").skip(4).take(7).collect();
    assert!(cells.iter().all(|c| !c.contains("—")), "{row}");

    // The strict study: red, its failed QC gate and the refused fea_check named.
    let strict = section(&html, "strict");
    assert!(
        strict.contains("class=\"study failed flagged\""),
        "{strict}"
    );
    assert!(
        strict.contains("QC gate failed: minimum scaled Jacobian"),
        "{strict}"
    );
    assert!(strict.contains("fea_check failed"), "{strict}");
    // The broken study shows its error.
    let broken = section(&html, "broken");
    assert!(
        broken.contains("class=\"study failed flagged\"") && broken.contains("load failed"),
        "{broken}"
    );

    let Some(browser) = chromium() else {
        assert!(
            std::env::var("CI").as_deref() != Ok("true"),
            "chromium is required under CI=true (scripts/setup.sh installs the Debian package)"
        );
        eprintln!(
            "SKIPPED the browser check of report.html: no chromium on PATH (apt-get install chromium)"
        );
        return;
    };
    let profile = dir.path().join("chromium-profile");
    // A tall window keeps every image in the viewport.
    let dom = headless(
        &browser,
        &profile,
        &page,
        &["--window-size=1400,20000", "--dump-dom"],
    );
    let images = attr(&dom, "data-images").unwrap_or_else(|| {
        panic!(
            "the page script did not run:\n{}",
            &dom[..dom.len().min(2000)]
        )
    });
    assert!(
        images >= 5 + 6,
        "{images} images (5 plots + 6 pictures at least)"
    );
    assert_eq!(
        attr(&dom, "data-broken-images"),
        Some(0),
        "broken images in the page"
    );
    assert_eq!(
        attr(&dom, "data-pending-images"),
        Some(0),
        "images still loading"
    );

    if let Some(docs) = std::env::var_os("PIPELINE_REPORT_SCREENSHOT") {
        let docs = PathBuf::from(docs);
        std::fs::create_dir_all(&docs).expect("mkdir");
        let shot = docs.join("report-screenshot.png");
        headless(
            &browser,
            &profile,
            &page,
            &[
                "--window-size=1400,1800",
                &format!("--screenshot={}", shot.display()),
            ],
        );
        assert!(shot.is_file());
        for view in ["commissural", "snapshot3d"] {
            std::fs::copy(
                files.join(format!("phantom-000/{view}.png")),
                docs.join(format!("report-{view}.png")),
            )
            .expect("copy");
        }
    }
}
