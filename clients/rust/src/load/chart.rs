//! The SVG chart of a run (plotters): client latency over time per session, and the
//! server's mean time per stage.

use plotters::prelude::*;
use std::path::Path;

use super::Report;

const STAGES: [&str; 5] = ["queue", "decode", "vit", "llm", "action"];

pub fn write_svg(report: &Report, path: &Path) -> anyhow::Result<()> {
    let root = SVGBackend::new(path, (1000, 700)).into_drawing_area();
    root.fill(&WHITE)?;
    let (top, bottom) = root.split_vertically(430);

    let ok: Vec<_> = report
        .samples
        .iter()
        .filter(|s| s.server.is_some())
        .collect();
    let t_max = report.wall_s.max(1e-3);
    let l_max = ok.iter().map(|s| s.latency_ms).fold(1.0, f64::max) * 1.1;
    let mut chart = ChartBuilder::on(&top)
        .caption("client latency over time", ("sans-serif", 20))
        .margin(15)
        .x_label_area_size(35)
        .y_label_area_size(55)
        .build_cartesian_2d(0.0..t_max, 0.0..l_max)?;
    chart
        .configure_mesh()
        .x_desc("seconds since start")
        .y_desc("latency (ms)")
        .draw()?;
    for session in 0..report.sessions {
        let color = Palette99::pick(session).to_rgba();
        let points: Vec<(f64, f64)> = ok
            .iter()
            .filter(|s| s.session == session)
            .map(|s| (s.sent_s, s.latency_ms))
            .collect();
        chart
            .draw_series(LineSeries::new(
                points.iter().copied(),
                color.stroke_width(1),
            ))?
            .label(format!("session {session}"))
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 15, y)], color));
        chart.draw_series(points.iter().map(|&p| Circle::new(p, 2, color.filled())))?;
    }
    if report.sessions <= 16 {
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()?;
    }

    let means: Vec<f64> = STAGES.iter().map(|s| report.server_mean_ms[s]).collect();
    let m_max = means.iter().copied().fold(1e-3, f64::max) * 1.2;
    let mut bars = ChartBuilder::on(&bottom)
        .caption("server time per stage (mean ms)", ("sans-serif", 20))
        .margin(15)
        .x_label_area_size(35)
        .y_label_area_size(55)
        .build_cartesian_2d((0..STAGES.len()).into_segmented(), 0.0..m_max)?;
    bars.configure_mesh()
        .disable_x_mesh()
        .x_label_formatter(&|x| match x {
            SegmentValue::CenterOf(i) => STAGES.get(*i).copied().unwrap_or("").to_string(),
            _ => String::new(),
        })
        .y_desc("ms")
        .draw()?;
    bars.draw_series(
        Histogram::vertical(&bars)
            .style(BLUE.mix(0.6).filled())
            .margin(20)
            .data(means.iter().enumerate().map(|(i, &m)| (i, m))),
    )?;
    root.present()?;
    Ok(())
}
