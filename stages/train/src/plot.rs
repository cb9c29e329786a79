//! Loss curves of a training run as SVG (`loss_curve.svg` in the model folder): the total loss
//! and the Chamfer term per step (smoothed over 20 steps), and the validation CD.

use plotters::prelude::*;

use crate::params::{StepRecord, ValRecord};

fn smooth(v: &[f64], w: usize) -> Vec<f64> {
    (0..v.len())
        .map(|i| {
            let lo = i.saturating_sub(w - 1);
            v[lo..=i].iter().sum::<f64>() / (i + 1 - lo) as f64
        })
        .collect()
}

/// The figure, or the plotting error as text.
pub fn loss_svg(history: &[StepRecord], vals: &[ValRecord]) -> Result<String, String> {
    let mut out = String::new();
    {
        let root = SVGBackend::with_string(&mut out, (900, 420)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| e.to_string())?;
        let (left, right) = root.split_horizontally(450);
        let steps = history.len().max(1) as f64;
        let total: Vec<f64> = smooth(
            &history.iter().map(|r| r.terms.total).collect::<Vec<_>>(),
            20,
        );
        let cham: Vec<f64> = smooth(
            &history.iter().map(|r| r.terms.chamfer).collect::<Vec<_>>(),
            20,
        );
        let ymax = total
            .iter()
            .chain(&cham)
            .copied()
            .filter(|x| x.is_finite())
            .fold(1e-6, f64::max)
            * 1.05;
        let mut c = ChartBuilder::on(&left)
            .caption("training loss (20-step mean)", ("sans-serif", 16))
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(55)
            .build_cartesian_2d(0f64..steps, 0f64..ymax)
            .map_err(|e| e.to_string())?;
        c.configure_mesh()
            .x_desc("step")
            .y_desc("loss")
            .draw()
            .map_err(|e| e.to_string())?;
        c.draw_series(LineSeries::new(
            total.iter().enumerate().map(|(i, &y)| (i as f64, y)),
            &BLUE,
        ))
        .map_err(|e| e.to_string())?
        .label("total")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], BLUE));
        c.draw_series(LineSeries::new(
            cham.iter().enumerate().map(|(i, &y)| (i as f64, y)),
            &RED,
        ))
        .map_err(|e| e.to_string())?
        .label("Chamfer (mm²)")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], RED));
        c.configure_series_labels()
            .border_style(BLACK)
            .background_style(WHITE)
            .draw()
            .map_err(|e| e.to_string())?;

        let vmax = vals
            .iter()
            .map(|v| v.cd_mm)
            .filter(|x| x.is_finite())
            .fold(1e-6, f64::max)
            * 1.1;
        let mut c = ChartBuilder::on(&right)
            .caption("validation CD (mm)", ("sans-serif", 16))
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(55)
            .build_cartesian_2d(0f64..steps, 0f64..vmax)
            .map_err(|e| e.to_string())?;
        c.configure_mesh()
            .x_desc("step")
            .y_desc("mm")
            .draw()
            .map_err(|e| e.to_string())?;
        c.draw_series(LineSeries::new(
            vals.iter().map(|v| (v.step as f64, v.cd_mm)),
            &GREEN.mix(0.9),
        ))
        .map_err(|e| e.to_string())?;
        c.draw_series(
            vals.iter()
                .map(|v| Circle::new((v.step as f64, v.cd_mm), 3, GREEN.filled())),
        )
        .map_err(|e| e.to_string())?;
        root.present().map_err(|e| e.to_string())?;
    }
    Ok(out)
}
