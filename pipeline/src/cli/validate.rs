//! `pipeline validate cohort.yaml`: schema, study ids, paths, CT headers and stage params,
//! and every check of the heart stage that needs no stage output (the template bundle loads,
//! the model fits the template, each study's crop grid is the model's, its backend is built),
//! without running any stage.

use std::path::PathBuf;

use crate::cohort;
use crate::errors::ExpectedError;
use crate::exit_codes::PipelineExitCode;
use crate::stages::Registry;

#[derive(Debug, Clone, clap::Args)]
pub struct ValidateArgs {
    /// The cohort file.
    pub cohort: PathBuf,
}

pub fn run(args: &ValidateArgs, registry: &'static Registry) -> anyhow::Result<u8> {
    let problems = check(args, registry)?;
    if problems.is_empty() {
        return Ok(PipelineExitCode::OK);
    }
    for p in &problems {
        eprintln!("error: {p}");
    }
    Err(ExpectedError::Invalid(format!(
        "{} problem(s) in `{}`",
        problems.len(),
        args.cohort.display()
    ))
    .into())
}

/// Every problem found, one line each (empty: valid). Schema errors stop early.
pub fn check(args: &ValidateArgs, registry: &'static Registry) -> anyhow::Result<Vec<String>> {
    let cohort = cohort::load(&args.cohort, registry).map_err(ExpectedError::from)?;
    let mut problems = Vec::new();
    let reads = |f: fn(&crate::stages::Reads) -> bool| {
        registry
            .stages()
            .filter(move |s| f(&s.reads()))
            .map(|s| s.id())
    };
    for (field, path, stages) in [
        (
            "template",
            &cohort.template,
            reads(|r| r.bundle).collect::<Vec<_>>(),
        ),
        (
            "model",
            &cohort.model,
            reads(|r| r.weights).collect::<Vec<_>>(),
        ),
    ] {
        match path {
            Some(p) if !p.exists() => {
                problems.push(format!("`{field}`: `{}` does not exist", p.display()))
            }
            // Not a problem: `run` leaves those stages out and says so (plan notes).
            None if !stages.is_empty() => {
                println!(
                    "note: no `{field}:`, so stage(s) {} will not run",
                    stages.join(", ")
                );
            }
            _ => {}
        }
    }
    problems.extend(model_checks(&cohort, registry));
    let reads_ct = registry.stages().any(|s| s.reads().ct);
    for study in &cohort.studies {
        let id = &study.info.id;
        if reads_ct && let Err(e) = crate::stages::check_ct(&study.info) {
            problems.push(format!(
                "study `{id}`: CT `{}`: {e}",
                study.info.ct.display()
            ));
        }
        for stage in registry.stages() {
            if let Err(e) = stage.bind(&cohort.options_for(study, stage.id()), Some(&study.info)) {
                problems.push(format!("study `{id}`, stage `{}`: {e}", stage.id()));
            }
        }
    }
    if problems.is_empty() {
        eprintln!(
            "ok: cohort `{}`: {} studies, stages {}",
            cohort.name,
            cohort.studies.len(),
            registry.ids().join(" → ")
        );
    }
    Ok(problems)
}

/// The heart stage's checks that need no stage output, run on the cohort's template and model
/// (when a registered stage reads them and they exist): the bundle loads, the model folder
/// loads and fits the template (`tavr_infer::expected_grid`), and per study the crop grid is
/// the one the model expects and the heart backend is built into this binary. Each problem
/// names the cohort field; a problem shared by every study is reported once.
fn model_checks(cohort: &cohort::Cohort, registry: &Registry) -> Vec<String> {
    let mut problems: Vec<String> = Vec::new();
    let mut push = |p: String| {
        if !problems.contains(&p) {
            problems.push(p);
        }
    };
    let reads = |f: fn(&crate::stages::Reads) -> bool| registry.stages().any(|s| f(&s.reads()));
    let manifest = match &cohort.template {
        Some(t) if reads(|r| r.bundle) && t.exists() => {
            match tavr_template::bundle::Bundle::load(t) {
                Ok(b) => Some(b.manifest),
                Err(e) => {
                    push(format!("`template`: {}", crate::stages::chain(&e)));
                    None
                }
            }
        }
        _ => None,
    };
    let model = match &cohort.model {
        Some(m) if reads(|r| r.weights) && m.exists() => {
            match crate::stages::heart::model_files(m) {
                Ok(files) => Some((m, files)),
                Err(e) => {
                    push(format!("`model`: {e}"));
                    None
                }
            }
        }
        _ => None,
    };
    // The grid the heart stage will accept, when the template and the model fit together.
    let grid = match (&manifest, &model) {
        (Some(b), Some((path, files))) => match tavr_infer::expected_grid(files, b) {
            Ok(g) => Some(g),
            Err(e) => {
                push(format!(
                    "`model`: `{}` does not fit template bundle `{}`: {}",
                    path.display(),
                    b.name,
                    crate::stages::chain(&e)
                ));
                None
            }
        },
        _ => None,
    };
    let deck = registry.get("deck");
    let (Some(crop), Some(heart)) = (registry.get("crop"), registry.get("heart")) else {
        return problems;
    };
    for (i, study) in cohort.studies.iter().enumerate() {
        // The field that sets an option: the study's own `stages:` or the cohort's.
        let field = |stage: &str, names: &[&str]| {
            let own = study
                .overrides
                .get(stage)
                .and_then(|o| o.as_object())
                .is_some_and(|o| names.iter().any(|n| o.contains_key(*n)));
            let names = names.join("`/`");
            if own {
                format!("studies[{i}] ({}): `stages.{stage}.{names}`", study.info.id)
            } else {
                format!("`stages.{stage}.{names}`")
            }
        };
        if let Some(g) = grid
            && let Ok(v) = crop.bind(&cohort.options_for(study, "crop"), Some(&study.info))
            && let Ok(p) = serde_json::from_value::<tavr_volume::CropParams>(v)
            && let Err(e) = tavr_infer::check_crop_grid(p.size, p.spacing_mm, g)
        {
            push(format!("{}: {e}", field("crop", &["size", "spacing_mm"])));
        }
        if let Ok(v) = heart.bind(&cohort.options_for(study, "heart"), Some(&study.info))
            && let Ok(p) = serde_json::from_value::<tavr_infer::HeartParams>(v)
            && !p.backend.is_built()
        {
            let name = serde_json::to_value(p.backend)
                .ok()
                .and_then(|v| v.as_str().map(str::to_string))
                .unwrap_or_else(|| format!("{:?}", p.backend));
            push(format!(
                "{}: backend `{name}` is not built into this binary (hint: `cargo build --release -p pipeline --features tavr-infer/{name}`, or use `flex`)",
                field("heart", &["backend"])
            ));
        }
        if let Some(deck) = deck
            && let Ok(v) = deck.bind(&cohort.options_for(study, "deck"), Some(&study.info))
            && let Ok(p) = serde_json::from_value::<tavr_deck::DeckParams>(v)
            && let Err(e) = p.device.check()
        {
            push(format!("{}: {e}", field("deck", &["device"])));
        }
    }
    problems
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    use super::{ValidateArgs, check};

    /// A temp dir with a tiny CT, a model folder (`config.json`, `input.json`, weights that
    /// validate does not read) and `cohort.yaml` naming the shipped coarse bundle.
    struct Fixture {
        dir: tempfile::TempDir,
    }

    impl Fixture {
        fn new(input: &str, config: &str) -> Fixture {
            let dir = tempfile::tempdir().expect("tmp");
            let n = 8;
            let affine = tavr_volume::Affine::scale_translate([2.0; 3], [-8.0; 3]);
            tavr_volume::write_nifti_i16(
                dir.path().join("s1.nii.gz"),
                [n; 3],
                &vec![40i16; n * n * n],
                &affine,
            )
            .expect("ct");
            let model = dir.path().join("model");
            std::fs::create_dir_all(&model).expect("mkdir");
            std::fs::write(model.join("config.json"), config).expect("write");
            std::fs::write(model.join("input.json"), input).expect("write");
            std::fs::write(model.join("weights.bpk"), b"not read by validate").expect("write");
            Fixture { dir }
        }

        /// Problems of the cohort with `extra` YAML at the top level and `study` appended to
        /// the study's entry.
        fn problems(&self, extra: &str, study: &str) -> Vec<String> {
            let bundle =
                Path::new(env!("CARGO_MANIFEST_DIR")).join("../fea_templates/default-coarse");
            let text = format!(
                "cohort: v\nwork_dir: work\ntemplate: {}\nmodel: model\n{extra}studies:\n  - {{ id: s1, ct: s1.nii.gz{study} }}\n",
                bundle.display()
            );
            let file = self.dir.path().join("cohort.yaml");
            std::fs::write(&file, text).expect("write");
            check(&ValidateArgs { cohort: file }, crate::stages::registry()).expect("loads")
        }
    }

    const CONFIG: &str = r#"{"n_in": 1, "n_out": 3, "base": 8}"#;
    const INPUT_64: &str = r#"{"size": 64, "spacing_mm": 2.5}"#;

    #[test]
    fn a_crop_grid_the_model_refuses_is_a_problem_naming_the_field() {
        let f = Fixture::new(INPUT_64, CONFIG);
        // The model's grid is the default: valid.
        assert_eq!(f.problems("", ""), Vec::<String>::new());
        // The cohort's crop asks for another grid.
        let p = f.problems("stages:\n  crop: { size: 128, spacing_mm: 1.25 }\n", "");
        assert_eq!(p.len(), 1, "{p:?}");
        assert!(
            p[0].starts_with("`stages.crop.size`/`spacing_mm`: "),
            "{p:?}"
        );
        assert!(p[0].contains("expects 64³ at 2.5 mm"), "{p:?}");
        // A study's own override is named as such.
        let p = f.problems("", ", stages: { crop: { size: 96 } }");
        assert_eq!(p.len(), 1, "{p:?}");
        assert!(
            p[0].starts_with("studies[0] (s1): `stages.crop.size`/`spacing_mm`: crop is 96³"),
            "{p:?}"
        );
    }

    #[test]
    fn a_device_the_library_lacks_is_a_problem_naming_the_field() {
        let f = Fixture::new(INPUT_64, CONFIG);
        let p = f.problems(
            "stages:\n  deck: { device: { family: no-such-frame } }\n",
            "",
        );
        assert_eq!(p.len(), 1, "{p:?}");
        assert!(p[0].starts_with("`stages.deck.device`: "), "{p:?}");
        assert!(p[0].contains("no device family `no-such-frame`"), "{p:?}");
        let p = f.problems("", ", stages: { deck: { device: { size_mm: 31 } } }");
        assert_eq!(p.len(), 1, "{p:?}");
        assert!(
            p[0].starts_with("studies[0] (s1): `stages.deck.device`: "),
            "{p:?}"
        );
        assert!(p[0].contains("has no 31 mm size"), "{p:?}");
        assert_eq!(
            f.problems("stages:\n  deck: { device: { size_mm: 29 } }\n", ""),
            Vec::<String>::new()
        );
    }

    #[test]
    fn a_backend_not_built_is_a_problem_naming_the_field() {
        let f = Fixture::new(INPUT_64, CONFIG);
        let p = f.problems("stages:\n  heart: { backend: wgpu }\n", "");
        if tavr_infer::BackendKind::Wgpu.is_built() {
            assert_eq!(p, Vec::<String>::new());
        } else {
            assert_eq!(p.len(), 1, "{p:?}");
            assert!(
                p[0].starts_with("`stages.heart.backend`: backend `wgpu` is not built"),
                "{p:?}"
            );
        }
        assert_eq!(
            f.problems("stages:\n  heart: { backend: flex }\n", ""),
            Vec::<String>::new()
        );
    }

    #[test]
    fn a_model_that_does_not_fit_the_template_is_a_problem_naming_the_field() {
        // 64 × 2.0 mm = 128 mm across; the bundle's crop spans 128 × 1.25 = 160 mm.
        let f = Fixture::new(r#"{"size": 64, "spacing_mm": 2.0}"#, CONFIG);
        let p = f.problems("", "");
        assert_eq!(p.len(), 1, "{p:?}");
        assert!(p[0].starts_with("`model`: "), "{p:?}");
        assert!(
            p[0].contains("does not fit template bundle `default-coarse`")
                && p[0].contains("spans 160 mm"),
            "{p:?}"
        );
        // A net that is not 1-in, 3-out.
        let f = Fixture::new(INPUT_64, r#"{"n_in": 1, "n_out": 2, "base": 8}"#);
        let p = f.problems("", "");
        assert_eq!(p.len(), 1, "{p:?}");
        assert!(
            p[0].starts_with("`model`: ") && p[0].contains("3-out"),
            "{p:?}"
        );
    }
}
