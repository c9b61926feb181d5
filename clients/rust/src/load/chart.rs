//! The SVG chart of a run (plotters): a title naming the model, pacing and date; client
//! latency over time per session with its p99 and, open loop, the deadline; and the
//! server's mean time per stage. The legend sits in its own column right of the plot, so
//! it never hides a point.

use plotters::coord::Shift;
use plotters::element::DashedPathElement;
use plotters::prelude::*;
use std::path::Path;

use super::report::Pacing;
use super::Report;

const STAGES: [&str; 5] = ["queue", "decode", "vit", "llm", "action"];
const WIDTH: u32 = 1000;
const HEIGHT: u32 = 760;
const TITLE_HEIGHT: u32 = 64;
const LATENCY_HEIGHT: u32 = 420;
/// The legend's column, right of the latency plot.
const LEGEND_WIDTH: u32 = 240;
/// Sessions named one by one in the legend; more are summed up in one line.
const LEGEND_SESSIONS: usize = 12;

/// Session colours, each at least 3:1 against the white background (WCAG's bar for
/// graphics); they repeat past ten sessions.
pub const PALETTE: [RGBColor; 10] = [
    RGBColor(0x1f, 0x77, 0xb4),
    RGBColor(0xb4, 0x53, 0x09),
    RGBColor(0x15, 0x80, 0x3d),
    RGBColor(0x7c, 0x3a, 0xed),
    RGBColor(0x0f, 0x76, 0x6e),
    RGBColor(0xbe, 0x18, 0x5d),
    RGBColor(0x8c, 0x56, 0x4b),
    RGBColor(0x4d, 0x7c, 0x0f),
    RGBColor(0x1e, 0x3a, 0x8a),
    RGBColor(0x6b, 0x72, 0x80),
];
const INK: RGBColor = RGBColor(0x18, 0x20, 0x2b);
const DIM: RGBColor = RGBColor(0x4b, 0x55, 0x63);
/// The deadline: red, a colour no session takes.
const DEADLINE: RGBColor = RGBColor(0xdc, 0x26, 0x26);
const BARS: RGBColor = RGBColor(0x1f, 0x4e, 0x9a);

pub fn session_color(session: usize) -> RGBColor {
    PALETTE[session % PALETTE.len()]
}

pub fn write_svg(report: &Report, path: &Path) -> anyhow::Result<()> {
    let root = SVGBackend::new(path, (WIDTH, HEIGHT)).into_drawing_area();
    root.fill(&WHITE)?;
    let (title, rest) = root.split_vertically(TITLE_HEIGHT);
    let (top, bottom) = rest.split_vertically(LATENCY_HEIGHT);
    let (plot, legend) = top.split_horizontally(WIDTH - LEGEND_WIDTH);
    draw_title(report, &title)?;
    let lines = draw_latency(report, &plot)?;
    draw_legend(report, &lines, &legend)?;
    draw_stages(report, &bottom)?;
    root.present()?;
    Ok(())
}

/// `vla-load: MODEL, MODE` over the sessions, transport, start time and results.
fn draw_title(report: &Report, area: &DrawingArea<SVGBackend, Shift>) -> anyhow::Result<()> {
    let headline = format!("vla-load: {}, {}", report.model, report.mode);
    let details = format!(
        "{} sessions over {} · started {} · {:.1} s · {} of {} requests ok · {:.2} FPS · server batch {:.2}",
        report.sessions,
        report.transport,
        report.started_utc,
        report.wall_s,
        report.ok,
        report.requests,
        report.total_fps,
        report.mean_batch_size
    );
    area.draw(&Text::new(
        headline,
        (16, 12),
        ("sans-serif", 22)
            .into_font()
            .style(FontStyle::Bold)
            .color(&INK),
    ))?;
    area.draw(&Text::new(
        details,
        (16, 40),
        ("sans-serif", 14).into_font().color(&DIM),
    ))?;
    Ok(())
}

/// The horizontal reference lines drawn over the latencies: (label, ms, dashed, colour).
type RefLine = (String, f64, bool, RGBColor);

fn draw_latency(
    report: &Report,
    area: &DrawingArea<SVGBackend, Shift>,
) -> anyhow::Result<Vec<RefLine>> {
    let ok: Vec<_> = report
        .samples
        .iter()
        .filter(|s| s.server.is_some())
        .collect();
    let t_max = report.wall_s.max(1e-3);
    let mut lines: Vec<RefLine> = Vec::new();
    if !ok.is_empty() {
        let p99 = report.latency_ms.p99;
        lines.push((format!("p99 {p99:.1} ms"), p99, true, INK));
    }
    if let Some(d) = report.pacing.deadline_ms() {
        lines.push((format!("deadline {d:.0} ms"), d, false, DEADLINE));
    }
    // The deadline stays in view even when every chunk beat it by far.
    let l_max = ok
        .iter()
        .map(|s| s.latency_ms)
        .chain(lines.iter().map(|l| l.1))
        .fold(1.0, f64::max)
        * 1.1;
    let mut chart = ChartBuilder::on(area)
        .caption(
            "client latency over time",
            ("sans-serif", 18).into_font().color(&INK),
        )
        .margin(15)
        .x_label_area_size(35)
        .y_label_area_size(60)
        .build_cartesian_2d(0.0..t_max, 0.0..l_max)?;
    chart
        .configure_mesh()
        .x_desc("seconds since start")
        .y_desc("latency (ms)")
        .axis_desc_style(("sans-serif", 14).into_font().color(&INK))
        .label_style(("sans-serif", 12).into_font().color(&INK))
        .draw()?;
    for session in 0..report.sessions {
        let color = session_color(session);
        let points: Vec<(f64, f64)> = ok
            .iter()
            .filter(|s| s.session == session)
            .map(|s| (s.sent_s, s.latency_ms))
            .collect();
        chart.draw_series(LineSeries::new(
            points.iter().copied(),
            color.stroke_width(1),
        ))?;
        chart.draw_series(points.iter().map(|&p| Circle::new(p, 2, color.filled())))?;
    }
    for (_, ms, dashed, color) in &lines {
        let ends = [(0.0, *ms), (t_max, *ms)];
        match dashed {
            true => chart.draw_series(DashedLineSeries::new(ends, 8, 5, color.stroke_width(2)))?,
            false => chart.draw_series(LineSeries::new(ends, color.stroke_width(2)))?,
        };
    }
    Ok(lines)
}

/// The legend, in its own column: the sessions' colours, then the reference lines.
fn draw_legend(
    report: &Report,
    lines: &[RefLine],
    area: &DrawingArea<SVGBackend, Shift>,
) -> anyhow::Result<()> {
    let font = ("sans-serif", 14).into_font().color(&INK);
    let row = 22;
    let mut y = 50;
    let key = |y: i32| [(8, y), (30, y)];
    for session in 0..report.sessions.min(LEGEND_SESSIONS) {
        let color = session_color(session);
        area.draw(&PathElement::new(key(y), color.stroke_width(3)))?;
        area.draw(&Text::new(
            format!("session {session}"),
            (38, y - 7),
            font.clone(),
        ))?;
        y += row;
    }
    if report.sessions > LEGEND_SESSIONS {
        let more = report.sessions - LEGEND_SESSIONS;
        area.draw(&Text::new(
            format!("+ {more} more sessions"),
            (8, y - 7),
            font.clone().color(&DIM),
        ))?;
        y += row;
    }
    y += row / 2;
    for (label, _, dashed, color) in lines {
        match dashed {
            true => area.draw(&DashedPathElement::new(key(y), 6, 4, color.stroke_width(2)))?,
            false => area.draw(&PathElement::new(key(y), color.stroke_width(2)))?,
        }
        area.draw(&Text::new(label.clone(), (38, y - 7), font.clone()))?;
        y += row;
    }
    let note = match report.pacing {
        Pacing::Closed => report.missed_text(),
        Pacing::Open { .. } => format!("missed deadlines: {}", report.missed_deadlines),
        Pacing::Robot { .. } => format!("ran out of actions: {}", report.missed_deadlines),
    };
    area.draw(&Text::new(note, (8, y - 7), font.color(&DIM)))?;
    Ok(())
}

fn draw_stages(report: &Report, area: &DrawingArea<SVGBackend, Shift>) -> anyhow::Result<()> {
    let means: Vec<f64> = STAGES.iter().map(|s| report.server_mean_ms[s]).collect();
    let m_max = means.iter().copied().fold(1e-3, f64::max) * 1.2;
    // A slice has exactly one segment per stage (an integer range `0..n` has n + 1).
    let mut bars = ChartBuilder::on(area)
        .caption(
            format!(
                "server time per stage (mean ms; total {:.1} ms)",
                report.server_mean_ms["total"]
            ),
            ("sans-serif", 18).into_font().color(&INK),
        )
        .margin(15)
        .x_label_area_size(35)
        .y_label_area_size(60)
        .build_cartesian_2d(STAGES[..].into_segmented(), 0.0..m_max)?;
    bars.configure_mesh()
        .disable_x_mesh()
        .x_label_formatter(&|x| match x {
            SegmentValue::CenterOf(s) => s.to_string(),
            _ => String::new(),
        })
        .y_desc("ms")
        .axis_desc_style(("sans-serif", 14).into_font().color(&INK))
        .label_style(("sans-serif", 12).into_font().color(&INK))
        .draw()?;
    bars.draw_series(
        Histogram::vertical(&bars)
            .style(BARS.filled())
            .margin(20)
            .data(STAGES.iter().zip(&means).map(|(s, &m)| (s, m))),
    )?;
    Ok(())
}

#[cfg(test)]
#[path = "chart_tests.rs"]
mod tests;
