//! `pipeline train` (kill-free stop, refusal to overwrite, resume, fine-tuning with `--init-from`),
//! `pipeline average-weights`,
//! the model folder, and `pipeline eval` on a held-out phantom run with the trained model.

use std::path::Path;

use crate::util::{json, run, snapshot};

fn s(p: &Path) -> &str {
    p.to_str().expect("utf8")
}

/// The coarse template bundle.
fn coarse_bundle() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../fea_templates/default-coarse")
}

/// `pipeline phantom --out out --count count --seed seed` and `extra`, which must succeed.
fn phantoms(out: &Path, count: u32, seed: u64, extra: &[&str]) {
    let (count, seed) = (count.to_string(), seed.to_string());
    let mut args = vec![
        "phantom",
        "--out",
        s(out),
        "--count",
        &count,
        "--seed",
        &seed,
    ];
    args.extend_from_slice(extra);
    let (code, _, err) = run(&args);
    assert_eq!(code, 0, "{err}");
}

#[test]
fn train_resume_and_eval_on_phantoms() {
    let tmp = tempfile::tempdir().expect("tmp");
    let root = tmp.path();
    let bundle = coarse_bundle();
    let data = root.join("train");
    phantoms(&data, 3, 11, &["--template", s(&bundle)]);
    let model = root.join("model");
    let args = |extra: &[&str]| -> Vec<String> {
        let mut v: Vec<String> = [
            "train",
            "--data",
            s(&data.join("cohort.yaml")),
            "--bundle",
            s(&bundle),
            "--out",
            s(&model),
            "--input-size",
            "64",
            "--base-filters",
            "2",
            "--steps",
            "3",
            "--checkpoint-every",
            "1",
            "--validate-every",
            "2",
            "--max-points",
            "300",
            "--lr",
            "1e-3",
        ]
        .iter()
        .map(|x| x.to_string())
        .collect();
        v.extend(extra.iter().map(|x| x.to_string()));
        v
    };
    let call = |a: Vec<String>| run(&a.iter().map(String::as_str).collect::<Vec<_>>());

    // Two steps, then stop (as a kill after a checkpoint would leave it).
    let (code, _, err) = call(args(&["--stop-after", "2", "--keep-weights-from", "2"]));
    assert_eq!(code, 0, "{err}");
    assert_eq!(
        std::fs::read_to_string(model.join("checkpoint/LATEST"))
            .expect("LATEST")
            .trim(),
        "step-0000002"
    );
    // Without --resume nothing is overwritten.
    let (code, _, err) = call(args(&[]));
    assert_ne!(code, 0);
    assert!(
        err.contains("already holds a checkpoint") && err.contains("--resume"),
        "{err}"
    );
    let (code, out, err) = call(args(&["--resume", "--keep-weights-from", "2"]));
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("trained 3 of 3 steps"), "{out}");
    // The weights of checkpoints 2 and 3 (before and after the resume) are kept, not step 1's;
    // the last is the final checkpoint's.
    let kept: Vec<String> = std::fs::read_dir(model.join("snapshots"))
        .expect("snapshots")
        .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
        .collect::<std::collections::BTreeSet<_>>()
        .into_iter()
        .collect();
    assert_eq!(kept, ["step-0000002.bpk", "step-0000003.bpk"]);
    assert_eq!(
        std::fs::read(model.join("snapshots/step-0000003.bpk")).expect("kept"),
        std::fs::read(model.join("checkpoint/step-0000003/weights.bpk")).expect("checkpoint")
    );
    let log = std::fs::read_to_string(model.join("log.csv")).expect("log");
    assert_eq!(log.lines().count(), 4, "{log}");
    for f in [
        "config.json",
        "input.json",
        "weights.bpk",
        "val.csv",
        "loss_curve.svg",
        "train.json",
        "locator.nii.gz",
    ] {
        assert!(model.join(f).exists(), "{f}");
    }
    let input = json(&model.join("input.json"));
    assert_eq!(input["size"], 64);
    assert_eq!(input["spacing_mm"], 2.5);

    // Fine-tuning: a new run from the trained model keeps its width (no --base-filters) and its
    // atlas, and records the weights it started from; a net of another width is refused.
    let tuned = root.join("tuned");
    let tune = |extra: &[&str]| -> Vec<String> {
        let mut v: Vec<String> = [
            "train",
            "--data",
            s(&data.join("cohort.yaml")),
            "--bundle",
            s(&bundle),
            "--out",
            s(&tuned),
            "--init-from",
            s(&model),
            "--input-size",
            "64",
            "--steps",
            "1",
            "--max-points",
            "300",
        ]
        .iter()
        .map(|x| x.to_string())
        .collect();
        v.extend(extra.iter().map(|x| x.to_string()));
        v
    };
    let (code, _, err) = call(tune(&["--base-filters", "4"]));
    assert_ne!(code, 0);
    assert!(
        err.contains("config.json") && err.contains("2 base filters"),
        "{err}"
    );
    let (code, _, err) = call(tune(&["--val-fraction", "1"]));
    assert_ne!(code, 0);
    assert!(err.contains("--val-fraction"), "{err}");
    // Two of the three studies held out (the default 20 % holds out one).
    let (code, out, err) = call(tune(&["--val-fraction", "0.5"]));
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("trained 1 of 1 steps"), "{out}");
    let record = json(&tuned.join("train.json"));
    assert_eq!(
        record["val_studies"].as_array().map(Vec::len),
        Some(2),
        "{record}"
    );
    assert_eq!(
        json(&model.join("train.json"))["val_studies"]
            .as_array()
            .map(Vec::len),
        Some(1)
    );
    assert_eq!(record["params"]["net"]["base"], 2, "{record}");
    assert_eq!(
        record["params"]["init"].as_str().map(str::len),
        Some(64),
        "{record}"
    );
    assert_eq!(
        record["params"]["locator"],
        json(&model.join("train.json"))["params"]["locator"],
        "{record}"
    );
    assert!(
        record["init_from"]
            .as_str()
            .is_some_and(|p| p.ends_with("model")),
        "{record}"
    );
    let atlas = |d: &Path| std::fs::read(d.join("locator.nii.gz")).expect("atlas");
    assert_eq!(atlas(&tuned), atlas(&model));

    // The two models' weights averaged (same net): a file of the same size, announced with its
    // digest; a file of another net is refused with its path.
    let avg = root.join("avg.bpk");
    let (w1, w2) = (model.join("weights.bpk"), tuned.join("weights.bpk"));
    let (code, out, err) = run(&[
        "average-weights",
        "--model",
        s(&model),
        "--out",
        s(&avg),
        s(&w1),
        s(&w2),
    ]);
    assert_eq!(code, 0, "{err}");
    assert!(
        out.contains("averaged 2 weight files") && out.contains("BLAKE3"),
        "{out}"
    );
    assert_eq!(
        std::fs::metadata(&avg).expect("avg").len(),
        std::fs::metadata(&w1).expect("w1").len()
    );
    let cfg = root.join("cfg4");
    std::fs::create_dir_all(&cfg).expect("mkdir");
    std::fs::write(cfg.join("config.json"), r#"{"base": 4}"#).expect("write");
    std::fs::copy(&w1, cfg.join("weights.bpk")).expect("copy");
    let (code, _, err) = run(&[
        "average-weights",
        "--model",
        s(&cfg),
        "--out",
        s(&root.join("x.bpk")),
        s(&w1),
        s(&w2),
    ]);
    assert_ne!(code, 0);
    assert!(
        err.contains("weights.bpk") && err.contains("do not fit"),
        "{err}"
    );

    // A held-out study (other seed) through the heart stage with the trained model, then eval.
    let held = root.join("held");
    let (code, _, err) = run(&[
        "phantom",
        "--out",
        s(&held),
        "--count",
        "1",
        "--seed",
        "12",
        "--template",
        s(&bundle),
        "--model",
        s(&model),
    ]);
    assert_eq!(code, 0, "{err}");
    let cohort = held.join("cohort.yaml");
    let (code, _, err) = run(&["run", s(&cohort), "--only", "heart", "-q"]);
    assert_eq!(code, 0, "{err}");
    // The model's locator atlas placed the crop.
    let crops: Vec<(String, Vec<u8>)> = snapshot(&held.join("work"), &[])
        .into_iter()
        .filter(|(p, _)| p.starts_with("store/") && p.ends_with("/out/crop.json"))
        .collect();
    assert!(!crops.is_empty(), "no crop.json under {}", held.display());
    for (p, bytes) in &crops {
        let v: serde_json::Value = serde_json::from_slice(bytes).expect("crop.json");
        assert_eq!(v["centre_choice"]["kind"], "atlas", "{p}");
    }
    let (code, out, err) = run(&["eval", s(&cohort)]);
    assert_eq!(code, 0, "{err}");
    assert!(
        out.contains("deepcarve") && out.contains("template_rigid") && out.contains("affine_fit"),
        "{out}"
    );
    let summary = json(&held.join("work/eval/summary.json"));
    let methods = summary["methods"].as_array().expect("methods");
    assert_eq!(methods.len(), 3);
    for m in methods {
        let cd = m["cd_mm"][0].as_f64().expect("cd");
        assert!(cd.is_finite() && cd > 0.0 && cd < 50.0, "{m}");
    }
    // The oracle affine fit is at least as close as the rigid template it starts from.
    let cd = |name: &str| {
        methods.iter().find(|m| m["method"] == name).expect(name)["cd_mm"][0]
            .as_f64()
            .expect("cd")
    };
    assert!(
        cd("affine_fit") <= cd("template_rigid") + 1e-6,
        "affine {} rigid {}",
        cd("affine_fit"),
        cd("template_rigid")
    );
    let csv = std::fs::read_to_string(held.join("work/eval/metrics.csv")).expect("csv");
    assert_eq!(csv.lines().count(), 1 + 3 * 6, "{csv}");
    // Per-landmark errors: 9 per method, and their mean is the method's Corr.
    let lcsv =
        std::fs::read_to_string(held.join("work/eval/landmarks.csv")).expect("landmarks.csv");
    assert_eq!(lcsv.lines().count(), 1 + 3 * 9, "{lcsv}");
    for m in methods {
        let l = m["landmarks"].as_array().expect("landmarks");
        assert_eq!(l.len(), 9, "{m}");
        assert_eq!(l[0][0], "commissure1");
        assert_eq!(l[8][0], "tip3");
        let mean = l
            .iter()
            .map(|x| x[1][0].as_f64().expect("mean"))
            .sum::<f64>()
            / 9.0;
        let corr = m["corr_mm"][0].as_f64().expect("corr");
        assert!(
            (mean - corr).abs() < 1e-9,
            "landmark mean {mean} vs Corr {corr}"
        );
    }
}

/// `pipeline phantom --labels` writes label maps and a cohort naming them; `pipeline train`
/// trains from them; a wrong label map is refused naming the study, the file and the field.
#[test]
fn train_from_label_maps() {
    let tmp = tempfile::tempdir().expect("tmp");
    let root = tmp.path();
    let bundle = coarse_bundle();
    let data = root.join("train");
    phantoms(&data, 2, 13, &["--labels"]);
    let labels = data.join("phantom-000/truth/labels.nii.gz");
    let vol =
        tavr_volume::read_volume(&labels, &tavr_volume::ReadOptions::default()).expect("label map");
    let ct = tavr_volume::read_volume(
        data.join("phantom-000/ct.nii.gz"),
        &tavr_volume::ReadOptions::default(),
    )
    .expect("ct");
    assert_eq!((vol.dims, vol.affine), (ct.dims, ct.affine));
    let mut seen = std::collections::BTreeSet::new();
    for v in &vol.data {
        seen.insert(*v as i64);
    }
    assert_eq!(seen.into_iter().collect::<Vec<_>>(), [0, 1, 2, 3, 4, 5]);
    let cohort = data.join("cohort-labels.yaml");
    let text = std::fs::read_to_string(&cohort).expect("cohort-labels.yaml");
    assert!(
        text.contains("truth: { labels: phantom-001/truth/labels.nii.gz, map: { LV: 1, AORTA: 2"),
        "{text}"
    );
    let train = |cohort: &Path, out: &Path| {
        run(&[
            "train",
            "--data",
            s(cohort),
            "--bundle",
            s(&bundle),
            "--out",
            s(out),
            "--base-filters",
            "2",
            "--steps",
            "2",
            "--validate-every",
            "2",
            "--max-points",
            "300",
            "--val-fraction",
            "0.5",
        ])
    };
    let model = root.join("model");
    let (code, out, err) = train(&cohort, &model);
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("trained 2 of 2 steps"), "{out}");
    let record = json(&model.join("train.json"));
    assert!(
        record["best_val_cd_mm"]
            .as_f64()
            .is_some_and(f64::is_finite),
        "{record}"
    );

    // A map that gives the aortic wall's label to nothing: the error names the study, the file
    // and the field, and exits 96 (invalid input).
    let bad = root.join("bad.yaml");
    std::fs::write(
        &bad,
        text.replace("AORTA: 2, LEAFLET1: 3", "AORTA: 7, LEAFLET1: 3")
            .replace(
                "work_dir: work",
                &format!("work_dir: {}", s(&root.join("w"))),
            ),
    )
    .expect("write");
    let bad = {
        // Relative paths resolve against the cohort file: keep it beside the studies.
        let p = data.join("bad.yaml");
        std::fs::rename(&bad, &p).expect("move");
        p
    };
    let (code, _, err) = train(&bad, &root.join("model-bad"));
    assert_eq!(code, 96, "{err}");
    assert!(
        err.contains("study `phantom-00")
            && err.contains("labels.nii.gz")
            && err.contains("holds label 2")
            && err.contains("`map`"),
        "{err}"
    );
}

/// `--normalise-blood-hu` and `--centre-jitter-mm` end to end: the trained model's `input.json`
/// records both, and a cohort naming that model crops with the same normalisation (the scan's
/// blood pool scaled onto the target) and re-centres once.
#[test]
fn a_model_trained_with_normalisation_and_jitter_is_run_with_both() {
    let tmp = tempfile::tempdir().expect("tmp");
    let root = tmp.path();
    let bundle = coarse_bundle();
    let data = root.join("ph");
    phantoms(&data, 2, 11, &["--template", s(&bundle)]);
    let model = root.join("model");
    let (code, _, err) = run(&[
        "train",
        "--data",
        s(&data.join("cohort.yaml")),
        "--bundle",
        s(&bundle),
        "--out",
        s(&model),
        "--input-size",
        "64",
        "--base-filters",
        "2",
        "--steps",
        "1",
        "--max-points",
        "300",
        "--val-fraction",
        "0.5",
        "--centre-jitter-mm",
        "4",
        "--normalise-blood-hu",
        "400",
    ]);
    assert_eq!(code, 0, "{err}");
    let input = json(&model.join("input.json"));
    assert_eq!(input["normalise"]["enabled"], true, "{input}");
    assert_eq!(input["normalise"]["blood_hu"], 400.0, "{input}");
    assert_eq!(input["recentre_passes"], 1, "{input}");

    let text = std::fs::read_to_string(data.join("cohort.yaml")).expect("cohort");
    let cohort = data.join("with-model.yaml");
    std::fs::write(
        &cohort,
        text.replace(
            "work_dir: work",
            &format!("work_dir: work-m\nmodel: {}", s(&model)),
        ),
    )
    .expect("write");
    let (code, _, err) = run(&["run", s(&cohort), "--only", "heart", "-q"]);
    assert_eq!(code, 0, "{err}");
    let study = data.join("work-m/studies/phantom-000");
    let crop = json(&study.join("crop/crop.json"));
    let n = &crop["normalisation"];
    let measured = n["measured_blood_hu"].as_f64().expect("measured");
    let truth = json(&data.join("phantom-000/truth/anatomy.json"))["hu"]["blood"]
        .as_f64()
        .expect("blood");
    assert!(
        (measured - truth).abs() < 20.0,
        "blood pool {measured} HU, truth {truth}"
    );
    let scale = n["scale"].as_f64().expect("scale");
    assert!((scale - 400.0 / measured).abs() < 1e-9, "{n}");
    let heart = json(&study.join("heart/heart.json"));
    assert_eq!(heart["params"]["recentre_passes"], 1, "{heart}");
    // A second pass is made when the first suggests a move of at least `recentre_tol_mm`.
    let passes = heart["passes"].as_array().expect("passes");
    let first = passes[0]["shift_mm"].as_f64().expect("shift");
    assert_eq!(passes.len(), if first >= 1.0 { 2 } else { 1 }, "{heart}");
}
