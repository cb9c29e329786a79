//! `stages.deck.variants`: a grid of deck variants per study (COHORT.md, "Study variants").
//!
//! The grid is the Cartesian product of the listed values of each axis, in the order
//! `depth_below_annulus_mm` × `device_size`, each list in the order written. A variant's name
//! joins one part per axis the grid lists, in that order, with `-`:
//!
//! | axis | value | name part |
//! |---|---|---|
//! | `depth_below_annulus_mm` | a number (mm) | `d` + the number: `d3`, `d4.5`, `d-1` |
//! | `device_size` | `auto` (the size chosen from `qc.json`'s annulus) | `auto` |
//! | `device_size` | `+N` / `-N` (N sizes up / down in the family from that choice) | `pN` / `mN` |
//! | `device_size` | a size in mm of the family (`29`) | `s29` |
//!
//! so `{depth_below_annulus_mm: [3, 5], device_size: [auto, +1]}` gives `d3-auto`, `d3-p1`,
//! `d5-auto`, `d5-p1`. Names use only `[a-z0-9.-]` and start with a letter, so each is a
//! directory name (`studies/<id>/deck/<name>/`).

use serde_json::{Map, Value};

use crate::stages::{Variant, VariantGrid};

/// The grid's axes, in naming order.
const AXES: [&str; 2] = ["depth_below_annulus_mm", "device_size"];

/// One `device_size` value.
#[derive(Clone, Copy, Debug, PartialEq)]
enum SizeChoice {
    /// Chosen from the annulus (`device.size_mm` and `size_step` unset).
    Auto,
    /// Sizes up (positive) or down from the annulus's choice (`device.size_step`).
    Step(i32),
    /// A fixed size in mm (`device.size_mm`).
    Fixed(f64),
}

impl SizeChoice {
    fn parse(raw: &str) -> Result<SizeChoice, String> {
        let t = raw.trim();
        if t == "auto" {
            return Ok(SizeChoice::Auto);
        }
        if t.starts_with(['+', '-']) {
            return match t.parse::<i32>() {
                Ok(0) | Err(_) => Err(format!(
                    "`device_size` value `{raw}`: a size step is a signed non-zero whole number of sizes (`+1`, `-1`)"
                )),
                Ok(n) => Ok(SizeChoice::Step(n)),
            };
        }
        match t.parse::<f64>() {
            Ok(v) if v.is_finite() && v > 0.0 => Ok(SizeChoice::Fixed(v)),
            _ => Err(format!(
                "`device_size` value `{raw}` is not `auto`, a step (`+1`, `-1`) or a size in mm (`29`)"
            )),
        }
    }

    fn name(self) -> String {
        match self {
            SizeChoice::Auto => "auto".into(),
            SizeChoice::Step(n) if n > 0 => format!("p{n}"),
            SizeChoice::Step(n) => format!("m{}", n.unsigned_abs()),
            SizeChoice::Fixed(v) => format!("s{v}"),
        }
    }

    /// Applies the choice to the deck's `device` options (its family kept).
    fn apply(self, device: &mut Map<String, Value>) {
        device.remove("size_mm");
        device.remove("size_step");
        match self {
            SizeChoice::Auto => {}
            SizeChoice::Step(n) => {
                device.insert("size_step".into(), n.into());
            }
            SizeChoice::Fixed(v) => {
                device.insert("size_mm".into(), v.into());
            }
        }
    }
}

fn parse_depth(raw: &str) -> Result<f64, String> {
    match raw.trim().parse::<f64>() {
        Ok(v) if v.is_finite() => Ok(v),
        _ => Err(format!(
            "`depth_below_annulus_mm` value `{raw}` is not a depth in mm"
        )),
    }
}

/// The grid's values per axis, checked: known axes only, each list non-empty, values of their
/// kind, no value twice.
struct Axes {
    depths: Option<Vec<f64>>,
    sizes: Option<Vec<SizeChoice>>,
}

fn axes(grid: &VariantGrid) -> Result<Axes, String> {
    if grid.is_empty() {
        return Err(format!(
            "`variants` lists no axis (expected {})",
            AXES.map(|a| format!("`{a}`")).join(" and/or ")
        ));
    }
    for (axis, values) in grid {
        if !AXES.contains(&axis.as_str()) {
            return Err(format!(
                "`variants`: unknown axis `{axis}`, expected {}",
                AXES.map(|a| format!("`{a}`")).join(" or ")
            ));
        }
        if values.is_empty() {
            return Err(format!("`variants.{axis}` is empty"));
        }
    }
    let parse = |axis: &str| grid.get(axis).map(Vec::as_slice);
    let depths = parse(AXES[0])
        .map(|v| {
            v.iter()
                .map(|r| parse_depth(r))
                .collect::<Result<Vec<_>, _>>()
        })
        .transpose()?;
    let sizes = parse(AXES[1])
        .map(|v| {
            v.iter()
                .map(|r| SizeChoice::parse(r))
                .collect::<Result<Vec<_>, _>>()
        })
        .transpose()?;
    Ok(Axes { depths, sizes })
}

/// The variants of `grid` with their deck options: `options` (the study's, without
/// `variants`) with each variant's depth and device size applied. Errors name the axis and
/// value; two values giving one name (`5` and `5.0`) are refused.
pub(crate) fn expand(options: &Value, grid: &VariantGrid) -> Result<Vec<Variant>, String> {
    let Axes { depths, sizes } = axes(grid)?;
    let base = match options {
        Value::Object(m) => m.clone(),
        _ => Map::new(),
    };
    let depth_list: Vec<Option<f64>> =
        depths.map_or(vec![None], |d| d.into_iter().map(Some).collect());
    let size_list: Vec<Option<SizeChoice>> =
        sizes.map_or(vec![None], |s| s.into_iter().map(Some).collect());
    let mut out: Vec<Variant> = Vec::new();
    for depth in &depth_list {
        for size in &size_list {
            let mut parts = Vec::new();
            let mut opts = base.clone();
            if let Some(d) = depth {
                parts.push(format!("d{d}"));
                opts.insert(AXES[0].into(), (*d).into());
            }
            if let Some(s) = size {
                parts.push(s.name());
                let mut device = match opts.remove("device") {
                    Some(Value::Object(m)) => m,
                    _ => Map::new(),
                };
                s.apply(&mut device);
                opts.insert("device".into(), Value::Object(device));
            }
            let name = parts.join("-");
            if out.iter().any(|v| v.name == name) {
                return Err(format!(
                    "`variants` gives the variant `{name}` twice (a value is listed twice)"
                ));
            }
            out.push(Variant {
                name,
                options: Value::Object(opts),
            });
        }
    }
    Ok(out)
}

/// Checks each variant's device against the library (family, fixed size): at plan time, so a
/// grid naming a size the family lacks is refused before any study runs. A `+N`/`-N` step
/// past the family's end can only be refused once the annulus is known, by that deck's job.
pub(crate) fn check_devices(variants: &[Variant]) -> Result<(), String> {
    for v in variants {
        let p: tavr_deck::DeckParams =
            serde_json::from_value(v.options.clone()).map_err(|e| e.to_string())?;
        p.device
            .check()
            .map_err(|e| format!("variant `{}`: {e}", v.name))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn grid(axes: &[(&str, &[&str])]) -> VariantGrid {
        axes.iter()
            .map(|(a, v)| (a.to_string(), v.iter().map(|s| s.to_string()).collect()))
            .collect()
    }

    fn names(v: &[Variant]) -> Vec<&str> {
        v.iter().map(|v| v.name.as_str()).collect()
    }

    #[test]
    fn the_grid_is_the_product_named_per_axis() {
        let g = grid(&[
            ("device_size", &["auto", "+1", "-2", "29"]),
            ("depth_below_annulus_mm", &["3", "4.5", "-1"]),
        ]);
        let base = json!({"device": {"family": "self-expanding-diamond", "size_mm": 26.0}});
        let v = expand(&base, &g).expect("grid");
        assert_eq!(
            names(&v),
            [
                "d3-auto",
                "d3-p1",
                "d3-m2",
                "d3-s29",
                "d4.5-auto",
                "d4.5-p1",
                "d4.5-m2",
                "d4.5-s29",
                "d-1-auto",
                "d-1-p1",
                "d-1-m2",
                "d-1-s29"
            ]
        );
        // Each variant's options: the depth, and the size replacing the base's (family kept).
        assert_eq!(
            v[0].options,
            json!({"depth_below_annulus_mm": 3.0, "device": {"family": "self-expanding-diamond"}})
        );
        assert_eq!(
            v[5].options,
            json!({"depth_below_annulus_mm": 4.5, "device": {"family": "self-expanding-diamond", "size_step": 1}})
        );
        assert_eq!(v[6].options["device"]["size_step"], json!(-2));
        assert_eq!(v[3].options["device"]["size_mm"], json!(29.0));
        // Names are directory names.
        for n in names(&v) {
            assert!(n.starts_with(|c: char| c.is_ascii_lowercase()), "{n}");
            assert!(
                n.bytes()
                    .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b"-.".contains(&b)),
                "{n}"
            );
        }
    }

    #[test]
    fn one_axis_names_by_that_axis_only() {
        let v = expand(
            &json!({}),
            &grid(&[("depth_below_annulus_mm", &["3", "5", "7"])]),
        )
        .expect("grid");
        assert_eq!(names(&v), ["d3", "d5", "d7"]);
        assert_eq!(v[2].options, json!({"depth_below_annulus_mm": 7.0}));
        let v = expand(
            &json!({"depth_below_annulus_mm": 4.0}),
            &grid(&[("device_size", &["auto", "-1"])]),
        )
        .expect("grid");
        assert_eq!(names(&v), ["auto", "m1"]);
        assert_eq!(v[1].options["depth_below_annulus_mm"], json!(4.0));
    }

    #[test]
    fn bad_grids_are_refused_naming_the_axis_and_value() {
        let err = |axes: &[(&str, &[&str])]| expand(&json!({}), &grid(axes)).expect_err("refused");
        assert!(err(&[]).contains("lists no axis"));
        assert!(err(&[("depth", &["3"])]).contains("unknown axis `depth`"));
        assert!(err(&[("device_size", &[])]).contains("`variants.device_size` is empty"));
        assert!(err(&[("depth_below_annulus_mm", &["deep"])]).contains("value `deep`"));
        assert!(err(&[("device_size", &["+0"])]).contains("value `+0`"));
        assert!(err(&[("device_size", &["big"])]).contains("value `big`"));
        assert!(err(&[("depth_below_annulus_mm", &["5", "5.0"])]).contains("`d5` twice"));
        // A fixed size the family lacks is refused by the device check.
        let v = expand(&json!({}), &grid(&[("device_size", &["27"])])).expect("grid");
        let e = check_devices(&v).expect_err("no 27 mm");
        assert!(
            e.contains("variant `s27`") && e.contains("no 27 mm size"),
            "{e}"
        );
        let v = expand(&json!({}), &grid(&[("device_size", &["auto", "+1", "29"])])).expect("grid");
        check_devices(&v).expect("library sizes");
    }
}
