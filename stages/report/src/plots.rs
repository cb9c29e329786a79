//! Cohort plots as SVG (plotters): histograms of the per-study quality figures and annulus
//! diameters, and time per stage. SVG leaves text to the browser, so no font files are needed.

use plotters::prelude::*;

use crate::facts::StudyFacts;
use crate::{Assets, CohortInput, ReportError};

/// One plot in the page.
pub struct Plot {
    pub title: String,
    pub src: String,
    pub width: u32,
    pub height: u32,
}

const W: u32 = 420;
const H: u32 = 280;
const BAR: RGBColor = RGBColor(70, 110, 180);

fn perr(name: &str) -> impl Fn(String) -> ReportError + '_ {
    move |message| ReportError::Plot {
        name: name.to_string(),
        message,
    }
}

/// Bin edges for `values`: `bins` equal bins over [min, max], widened when all are equal.
fn bins(values: &[f64], bins: usize) -> (f64, f64, Vec<usize>) {
    let (mut lo, mut hi) = values
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| {
            (a.min(v), b.max(v))
        });
    if (hi - lo).is_nan() || hi - lo <= 1e-9 * hi.abs().max(1.0) {
        let pad = (0.05 * lo.abs()).max(0.5);
        lo -= pad;
        hi += pad;
    }
    let mut counts = vec![0usize; bins];
    for &v in values {
        let i = (((v - lo) / (hi - lo)) * bins as f64).floor() as isize;
        counts[i.clamp(0, bins as isize - 1) as usize] += 1;
    }
    (lo, hi, counts)
}

/// A histogram of `values` as SVG text (a "no data" panel when empty).
pub fn histogram_svg(title: &str, x_label: &str, values: &[f64]) -> Result<String, String> {
    let values: Vec<f64> = values.iter().copied().filter(|v| v.is_finite()).collect();
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (W, H)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| e.to_string())?;
        if values.is_empty() {
            root.draw(&Text::new(
                format!("{title}: no data"),
                (20, (H / 2) as i32),
                ("sans-serif", 16).into_font(),
            ))
            .map_err(|e| e.to_string())?;
            root.present().map_err(|e| e.to_string())?;
            drop(root);
            return Ok(svg);
        }
        let nb = (values.len() as f64).sqrt().ceil().clamp(5.0, 30.0) as usize;
        let (lo, hi, counts) = bins(&values, nb);
        // Integer count axis with one label per step (at most 6 labels).
        let max = counts.iter().copied().max().unwrap_or(1).max(1) as u32;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 16))
            .margin(8)
            .x_label_area_size(36)
            .y_label_area_size(40)
            .build_cartesian_2d(lo..hi, 0u32..max + max.div_ceil(10))
            .map_err(|e| e.to_string())?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .light_line_style(WHITE)
            .x_desc(x_label)
            .y_desc("studies")
            .x_labels(6)
            .y_labels((max as usize + 1).min(6))
            .draw()
            .map_err(|e| e.to_string())?;
        let w = (hi - lo) / nb as f64;
        chart
            .draw_series(
                counts
                    .iter()
                    .enumerate()
                    .filter(|(_, c)| **c > 0)
                    .map(|(i, &c)| {
                        let x0 = lo + i as f64 * w;
                        Rectangle::new(
                            [(x0 + 0.04 * w, 0), (x0 + 0.96 * w, c as u32)],
                            BAR.filled(),
                        )
                    }),
            )
            .map_err(|e| e.to_string())?;
        root.present().map_err(|e| e.to_string())?;
    }
    Ok(svg)
}

/// Median (bar) and maximum (dot) time per stage, log scale, as SVG text.
pub fn timing_svg(stages: &[String], times: &[Vec<f64>]) -> Result<String, String> {
    let mut svg = String::new();
    let width = (80 + 56 * stages.len() as u32).max(W);
    {
        let root = SVGBackend::with_string(&mut svg, (width, H)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| e.to_string())?;
        let all: Vec<f64> = times
            .iter()
            .flatten()
            .copied()
            .filter(|t| *t > 0.0 && t.is_finite())
            .collect();
        if all.is_empty() {
            root.draw(&Text::new(
                "time per stage: no recorded times",
                (20, (H / 2) as i32),
                ("sans-serif", 16).into_font(),
            ))
            .map_err(|e| e.to_string())?;
            root.present().map_err(|e| e.to_string())?;
            drop(root);
            return Ok(svg);
        }
        let lo = all.iter().copied().fold(f64::INFINITY, f64::min).min(0.01) * 0.5;
        let hi = all.iter().copied().fold(0.0, f64::max) * 2.0;
        let n = stages.len();
        let mut chart = ChartBuilder::on(&root)
            .caption("time per stage (bar: median, dot: max)", ("sans-serif", 16))
            .margin(8)
            .x_label_area_size(40)
            .y_label_area_size(48)
            .build_cartesian_2d(-0.5..(n as f64 - 0.5), (lo..hi).log_scale())
            .map_err(|e| e.to_string())?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_labels(n.max(1))
            .x_label_formatter(&|x| {
                let i = x.round();
                if (x - i).abs() < 1e-6 && i >= 0.0 {
                    stages.get(i as usize).cloned().unwrap_or_default()
                } else {
                    String::new()
                }
            })
            .y_desc("seconds")
            .y_label_formatter(&|v| {
                if *v >= 1.0 {
                    format!("{v:.0}")
                } else {
                    format!("{v:.2}")
                }
            })
            .draw()
            .map_err(|e| e.to_string())?;
        let med = |t: &[f64]| {
            let mut v: Vec<f64> = t.iter().copied().filter(|x| *x > 0.0).collect();
            v.sort_by(f64::total_cmp);
            (!v.is_empty()).then(|| v[v.len() / 2])
        };
        chart
            .draw_series(times.iter().enumerate().filter_map(|(i, t)| {
                let m = med(t)?;
                Some(Rectangle::new(
                    [(i as f64 - 0.35, lo), (i as f64 + 0.35, m)],
                    BAR.filled(),
                ))
            }))
            .map_err(|e| e.to_string())?;
        chart
            .draw_series(times.iter().enumerate().filter_map(|(i, t)| {
                let m = t
                    .iter()
                    .copied()
                    .filter(|x| *x > 0.0)
                    .fold(None, |a: Option<f64>, x| Some(a.map_or(x, |a| a.max(x))))?;
                Some(Circle::new((i as f64, m), 4, RED.filled()))
            }))
            .map_err(|e| e.to_string())?;
        root.present().map_err(|e| e.to_string())?;
    }
    Ok(svg)
}

/// Every cohort plot, placed through `assets`.
pub fn cohort_plots(
    input: &CohortInput,
    facts: &[StudyFacts],
    assets: &mut Assets,
) -> Result<Vec<Plot>, ReportError> {
    let col = |g: &dyn Fn(&StudyFacts) -> Option<f64>| -> Vec<f64> {
        facts.iter().filter_map(g).collect()
    };
    let mut specs: Vec<(&str, String, Vec<f64>)> = vec![
        (
            "min_jacobian",
            "min scaled Jacobian per study".into(),
            col(&|f| f.min_scaled_jacobian),
        ),
        (
            "mean_jacobian",
            "mean scaled Jacobian per study".into(),
            col(&|f| f.mean_scaled_jacobian),
        ),
        (
            "max_skew",
            "max skew per study".into(),
            col(&|f| f.max_skew),
        ),
        (
            "annulus",
            "annulus diameter (mm)".into(),
            col(&|f| f.annulus_mm),
        ),
    ];
    let cd = col(&|f| {
        f.chamfer
            .as_ref()
            .and_then(|c| c.as_ref().ok())
            .map(|c| c.mean_mm)
    });
    if !cd.is_empty() {
        specs.push(("chamfer", "Chamfer distance to truth (mm)".into(), cd));
    }
    for (key, title) in crate::abaqus::METRICS {
        let v: Vec<f64> = facts
            .iter()
            .flat_map(|f| f.abaqus.iter().filter_map(|j| j.get(key)))
            .collect();
        if !v.is_empty() {
            specs.push((key, title.to_string(), v));
        }
    }
    let mut out = Vec::new();
    for (name, title, values) in specs {
        let x = title
            .split(" per study")
            .next()
            .unwrap_or(&title)
            .to_string();
        let svg = histogram_svg(&title, &x, &values).map_err(perr(name))?;
        let src = assets.put_bytes(
            &format!("plots/{name}.svg"),
            svg.as_bytes(),
            "image/svg+xml",
        )?;
        out.push(Plot {
            title,
            src,
            width: W,
            height: H,
        });
    }
    let times: Vec<Vec<f64>> = input
        .stages
        .iter()
        .map(|st| {
            facts
                .iter()
                .filter_map(|f| {
                    f.stages
                        .iter()
                        .find(|(s, _, _)| s == st)
                        .and_then(|(_, _, t)| *t)
                })
                .collect()
        })
        .collect();
    let svg = timing_svg(&input.stages, &times).map_err(perr("timing"))?;
    let width = (80 + 56 * input.stages.len() as u32).max(W);
    let src = assets.put_bytes("plots/timing.svg", svg.as_bytes(), "image/svg+xml")?;
    out.push(Plot {
        title: "time per stage".into(),
        src,
        width,
        height: H,
    });
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_bins_count_every_value() {
        let (lo, hi, c) = bins(&[0.0, 0.1, 0.5, 1.0, 1.0], 4);
        assert_eq!((lo, hi), (0.0, 1.0));
        assert_eq!(c, [2, 0, 1, 2]);
        // All equal: widened, one bin holds them all.
        let (lo, hi, c) = bins(&[23.0, 23.0], 5);
        assert!(lo < 23.0 && hi > 23.0);
        assert_eq!(c.iter().sum::<usize>(), 2);
    }

    #[test]
    fn plots_are_svg_with_text_and_bars() {
        let svg =
            histogram_svg("annulus diameter (mm)", "mm", &[22.0, 23.5, 24.0, 26.0]).expect("svg");
        assert!(svg.starts_with("<svg"), "{}", &svg[..80]);
        assert!(svg.contains("annulus diameter (mm)"));
        assert!(svg.matches("<rect").count() >= 4, "background + bars");
        let empty = histogram_svg("x", "x", &[f64::NAN]).expect("svg");
        assert!(empty.contains("no data"));
        let t = timing_svg(
            &["load".into(), "heart".into()],
            &[vec![0.01, 0.02], vec![3.0]],
        )
        .expect("svg");
        assert!(t.contains("\nload\n") && t.contains("\nheart\n"), "{t}");
        assert!(t.contains("<circle"));
    }
}
