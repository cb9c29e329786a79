//! Cache keys: a Merkle chain over everything a job's output may depend on.
//!
//! Included: key format, stage id and version, study id, canonical params JSON (sorted keys,
//! defaults filled in), the source CT's content digest and frame, the bundle and weights
//! digests, and the keys of upstream jobs. Excluded on purpose: paths, thread counts, hosts,
//! times, the attempt number (moving a cohort or changing `--jobs` must not re-run anything).

use std::collections::BTreeMap;
use std::fmt;

use serde::{Deserialize, Serialize};

/// Bump whenever anything in this file changes how keys are computed.
pub const KEY_FORMAT: u32 = 1;

/// The source CT part of a key.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct SourceKey {
    /// BLAKE3 of the CT file's bytes; for a DICOM directory the series digest
    /// (`tavr_volume::dicom::combine_blake3` of its files' BLAKE3, independent of names).
    pub blake3: String,
    /// 4D frame index, if any.
    pub frame: Option<usize>,
}

/// Every component of a job's key, kept separately so a re-plan can say which one changed.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct KeyParts {
    /// [`KEY_FORMAT`].
    pub key_format: u32,
    /// Stage id.
    pub stage: String,
    /// Stage version.
    pub stage_version: u32,
    /// Study id (outputs such as deck headings may contain it).
    pub study: String,
    /// Canonical params.
    pub params: serde_json::Value,
    /// Source CT, when the stage reads it.
    pub source: Option<SourceKey>,
    /// Template bundle digest, when the stage reads it.
    pub bundle: Option<String>,
    /// Model weights digest, when the stage reads them.
    pub weights: Option<String>,
    /// Cohort name, when the stage writes it into its outputs (left out of the canonical
    /// JSON when absent, so the keys of the other stages are those of before it existed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cohort: Option<String>,
    /// Upstream stage id → that job's key.
    pub upstream: BTreeMap<String, CacheKey>,
}

/// A job key: 64 hex digits of BLAKE3.
#[derive(Clone, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(transparent)]
pub struct CacheKey(pub String);

impl fmt::Display for CacheKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl CacheKey {
    /// Whether this looks like a key (used before turning one into a path).
    pub fn is_valid(&self) -> bool {
        self.0.len() == 64
            && self
                .0
                .bytes()
                .all(|b| b.is_ascii_digit() || (b'a'..=b'f').contains(&b))
    }
}

impl KeyParts {
    /// The key: BLAKE3 over the canonical JSON of all parts.
    pub fn key(&self) -> CacheKey {
        let canon = canonical(&serde_json::to_value(self).unwrap_or(serde_json::Value::Null));
        let bytes = serde_json::to_vec(&canon).unwrap_or_default();
        CacheKey(blake3::hash(&bytes).to_hex().to_string())
    }

    /// Which parts differ from `old` (the last recorded key of the same study × stage).
    pub fn diff(&self, old: &KeyParts) -> Vec<KeyChange> {
        let mut out = Vec::new();
        if self.key_format != old.key_format {
            out.push(KeyChange::KeyFormat);
        }
        if self.stage_version != old.stage_version {
            out.push(KeyChange::StageVersion {
                old: old.stage_version,
                new: self.stage_version,
            });
        }
        if self.params != old.params {
            out.push(KeyChange::Params {
                fields: changed_fields(&old.params, &self.params),
            });
        }
        match (&old.source, &self.source) {
            (Some(a), Some(b)) if a.blake3 != b.blake3 => out.push(KeyChange::SourceContent),
            (Some(a), Some(b)) if a.frame != b.frame => out.push(KeyChange::Frame),
            (a, b) if a.is_some() != b.is_some() => out.push(KeyChange::SourceContent),
            _ => {}
        }
        if self.bundle != old.bundle {
            out.push(KeyChange::Bundle);
        }
        if self.weights != old.weights {
            out.push(KeyChange::Weights);
        }
        if self.cohort != old.cohort {
            out.push(KeyChange::Cohort);
        }
        let stages: std::collections::BTreeSet<&String> =
            self.upstream.keys().chain(old.upstream.keys()).collect();
        for s in stages {
            if self.upstream.get(s) != old.upstream.get(s) {
                out.push(KeyChange::Upstream { stage: s.clone() });
            }
        }
        if out.is_empty() && self.study != old.study {
            out.push(KeyChange::Study);
        }
        out
    }
}

/// One changed component of a key.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "part", rename_all = "snake_case")]
pub enum KeyChange {
    /// The key algorithm changed.
    KeyFormat,
    /// The stage's code version changed.
    StageVersion { old: u32, new: u32 },
    /// These params fields changed.
    Params { fields: Vec<String> },
    /// The source CT's bytes changed.
    SourceContent,
    /// The 4D frame changed.
    Frame,
    /// The template bundle changed.
    Bundle,
    /// The model weights changed.
    Weights,
    /// The cohort's name changed (a stage that writes it into its outputs).
    Cohort,
    /// An upstream job's key changed.
    Upstream { stage: String },
    /// The study id changed.
    Study,
}

impl fmt::Display for KeyChange {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            KeyChange::KeyFormat => f.write_str("key format"),
            KeyChange::StageVersion { old, new } => write!(f, "stage version {old} → {new}"),
            KeyChange::Params { fields } => write!(f, "params ({})", fields.join(", ")),
            KeyChange::SourceContent => f.write_str("source CT content"),
            KeyChange::Frame => f.write_str("frame"),
            KeyChange::Bundle => f.write_str("template bundle"),
            KeyChange::Weights => f.write_str("model weights"),
            KeyChange::Cohort => f.write_str("cohort name"),
            KeyChange::Upstream { stage } => write!(f, "upstream `{stage}`"),
            KeyChange::Study => f.write_str("study id"),
        }
    }
}

fn changed_fields(old: &serde_json::Value, new: &serde_json::Value) -> Vec<String> {
    match (old, new) {
        (serde_json::Value::Object(a), serde_json::Value::Object(b)) => {
            let keys: std::collections::BTreeSet<&String> = a.keys().chain(b.keys()).collect();
            keys.into_iter()
                .filter(|k| a.get(*k) != b.get(*k))
                .cloned()
                .collect()
        }
        _ => vec!["<all>".into()],
    }
}

/// JSON with every object's keys sorted, whatever map type serde_json was built with.
pub fn canonical(v: &serde_json::Value) -> serde_json::Value {
    match v {
        serde_json::Value::Object(m) => {
            let sorted: BTreeMap<&String, serde_json::Value> =
                m.iter().map(|(k, v)| (k, canonical(v))).collect();
            let mut out = serde_json::Map::new();
            for (k, v) in sorted {
                out.insert(k.clone(), v);
            }
            serde_json::Value::Object(out)
        }
        serde_json::Value::Array(a) => serde_json::Value::Array(a.iter().map(canonical).collect()),
        other => other.clone(),
    }
}

/// The params as a cache key sees them: every object that references a file by content —
/// both a `path` and a `blake3` field, as `tavr_volume::locator::AtlasRef` — loses its `path`.
/// Paths never enter keys (moving a model folder must not re-run the crops that read its
/// atlas); the content digest does.
pub fn without_file_paths(v: &serde_json::Value) -> serde_json::Value {
    match v {
        serde_json::Value::Object(m) => {
            let by_content =
                m.contains_key("path") && m.get("blake3").is_some_and(serde_json::Value::is_string);
            serde_json::Value::Object(
                m.iter()
                    .filter(|(k, _)| !(by_content && k.as_str() == "path"))
                    .map(|(k, v)| (k.clone(), without_file_paths(v)))
                    .collect(),
            )
        }
        serde_json::Value::Array(a) => {
            serde_json::Value::Array(a.iter().map(without_file_paths).collect())
        }
        other => other.clone(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn parts() -> KeyParts {
        KeyParts {
            key_format: KEY_FORMAT,
            stage: "crop".into(),
            stage_version: 1,
            study: "s001".into(),
            params: json!({"size": 64, "centre": null}),
            source: Some(SourceKey {
                blake3: "ab".into(),
                frame: None,
            }),
            bundle: None,
            weights: None,
            cohort: None,
            upstream: BTreeMap::from([("load".to_string(), CacheKey("11".repeat(32)))]),
        }
    }

    #[test]
    fn key_is_stable_and_ignores_param_order() {
        let a = parts();
        let mut b = parts();
        b.params = json!({"centre": null, "size": 64});
        assert_eq!(a.key(), b.key());
        assert!(a.key().is_valid());
        // Golden value: changing it means every store entry is invalidated; bump KEY_FORMAT.
        assert_eq!(
            a.key().0,
            "c1669fc8a73a36a1c5eb6010152b26ef18437ce732bab55a256cfeff1f8b052d"
        );
    }

    #[test]
    fn every_part_changes_the_key_and_is_named() {
        let base = parts();
        let mut variants: Vec<(KeyParts, KeyChange)> = Vec::new();
        let mut p = parts();
        p.stage_version = 2;
        variants.push((p, KeyChange::StageVersion { old: 1, new: 2 }));
        let mut p = parts();
        p.params = json!({"size": 48, "centre": null});
        variants.push((
            p,
            KeyChange::Params {
                fields: vec!["size".into()],
            },
        ));
        let mut p = parts();
        p.source = Some(SourceKey {
            blake3: "cd".into(),
            frame: None,
        });
        variants.push((p, KeyChange::SourceContent));
        let mut p = parts();
        p.source = Some(SourceKey {
            blake3: "ab".into(),
            frame: Some(3),
        });
        variants.push((p, KeyChange::Frame));
        let mut p = parts();
        p.bundle = Some("b".into());
        variants.push((p, KeyChange::Bundle));
        let mut p = parts();
        p.weights = Some("w".into());
        variants.push((p, KeyChange::Weights));
        let mut p = parts();
        p.cohort = Some("c".into());
        variants.push((p, KeyChange::Cohort));
        let mut p = parts();
        p.upstream.insert("load".into(), CacheKey("22".repeat(32)));
        variants.push((
            p,
            KeyChange::Upstream {
                stage: "load".into(),
            },
        ));
        let mut p = parts();
        p.study = "s002".into();
        variants.push((p, KeyChange::Study));
        for (v, change) in variants {
            assert_ne!(v.key(), base.key(), "{change}");
            assert_eq!(v.diff(&base), vec![change]);
        }
    }

    #[test]
    fn an_absent_cohort_name_leaves_the_key_as_before_the_field() {
        // The canonical JSON of a stage that does not read the cohort name has no `cohort`
        // member, so adding the field re-keyed nothing.
        let v = serde_json::to_value(parts()).expect("json");
        assert!(v.get("cohort").is_none(), "{v}");
    }

    #[test]
    fn canonical_sorts_nested_objects() {
        let v = json!({"b": {"z": 1, "a": [ {"y": 1, "x": 2} ]}, "a": 0});
        let s = serde_json::to_string(&canonical(&v)).expect("json");
        assert_eq!(s, r#"{"a":0,"b":{"a":[{"x":2,"y":1}],"z":1}}"#);
    }

    #[test]
    fn file_references_are_keyed_by_content_not_path() {
        let crop = |path: &str, blake3: &str| {
            let params =
                json!({"size": 64, "auto_centre": {"atlas": {"path": path, "blake3": blake3}}});
            KeyParts {
                params: without_file_paths(&canonical(&params)),
                ..parts()
            }
        };
        let here = crop("/home/a/bundle/model/locator.nii.gz", "aa");
        assert_eq!(
            crop("/mnt/moved/model/locator.nii.gz", "aa").key(),
            here.key()
        );
        let other = crop("/home/a/bundle/model/locator.nii.gz", "bb");
        assert_ne!(other.key(), here.key());
        assert_eq!(
            other.diff(&here),
            vec![KeyChange::Params {
                fields: vec!["auto_centre".into()]
            }]
        );
        // A `path` without a content digest beside it is a plain parameter and stays.
        let plain = json!({"out": {"path": "a"}});
        assert_eq!(without_file_paths(&plain), plain);
    }
}
