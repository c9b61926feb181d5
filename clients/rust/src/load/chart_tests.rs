//! The chart's layout read back from the SVG it writes: legend outside the plot, one bar
//! slot per stage, title, reference lines and colours.

use super::*;
use crate::load::report::{Sample, ServerSide};
use crate::load::LoadConfig;
use crate::Metadata;
use std::time::Duration;

fn server(total_ms: f64) -> ServerSide {
    ServerSide {
        chunk_index: 1,
        queue_ms: total_ms * 0.1,
        decode_ms: total_ms * 0.05,
        vit_ms: total_ms * 0.3,
        llm_ms: total_ms * 0.4,
        action_ms: total_ms * 0.15,
        total_ms,
        reuse: false,
        tokens_recomputed: 0,
        tokens_total: 0,
        batch_size: 1,
        batch_wait_ms: 0.0,
    }
}

/// `sessions` sessions, one request a second each for 10 s, latencies up to 90 ms
/// (the top right corner, where a legend inside the plot would sit, is full).
fn report(sessions: usize, rate_hz: Option<f64>) -> Report {
    let mut cfg = LoadConfig::new("http://127.0.0.1:1");
    cfg.sessions = sessions;
    cfg.rate_hz = rate_hz;
    let meta = Metadata {
        model: "tiny-model".into(),
        ..Default::default()
    };
    let samples = (0..sessions)
        .flat_map(|s| (0..10).map(move |t| (s, t)))
        .map(|(session, t)| {
            let latency_ms = 10.0 + 8.0 * t as f64 + session as f64;
            Sample {
                session,
                sent_s: t as f64,
                latency_ms,
                server: Some(server(latency_ms * 0.9)),
                error: None,
                rtc: None,
            }
        })
        .collect();
    Report::new(
        &cfg,
        &meta,
        Duration::from_secs(10),
        samples,
        // Open loop: one missed deadline per session (closed loop has none to miss).
        vec![u64::from(rate_hz.is_some()); sessions],
    )
}

fn svg(report: &Report) -> String {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("chart.svg");
    write_svg(report, &path).unwrap();
    std::fs::read_to_string(path).unwrap()
}

/// The value of `attr="…"` in an element's text.
fn attr(element: &str, attr: &str) -> Option<f64> {
    let start = element.find(&format!(" {attr}=\""))? + attr.len() + 3;
    element[start..].split('"').next()?.parse().ok()
}

fn elements<'a>(svg: &'a str, tag: &str) -> Vec<&'a str> {
    svg.split(&format!("<{tag}"))
        .skip(1)
        .map(|e| e.split('>').next().unwrap())
        .collect()
}

/// (x, text) of every `<text>`.
fn texts(svg: &str) -> Vec<(f64, String)> {
    svg.split("<text")
        .skip(1)
        .map(|t| {
            let (head, rest) = t.split_once('>').unwrap();
            let body = rest.split("</text>").next().unwrap().trim().to_string();
            (attr(head, "x").unwrap(), body)
        })
        .collect()
}

#[test]
fn the_legend_is_right_of_every_point() {
    let chart = svg(&report(4, Some(10.0)));
    let rightmost_point = elements(&chart, "circle")
        .iter()
        .map(|c| attr(c, "cx").unwrap())
        .fold(0.0, f64::max);
    let labels = texts(&chart);
    for s in 0..4 {
        let (x, _) = labels
            .iter()
            .find(|(_, t)| *t == format!("session {s}"))
            .unwrap_or_else(|| panic!("no legend entry for session {s}"));
        assert!(
            *x > rightmost_point,
            "session {s}'s legend at x {x}, a point at {rightmost_point}"
        );
    }
    // Every legend line fits in the image (a 14 px sans-serif letter is about 0.55 em
    // wide on average), with a long deadline label or the closed loop's note.
    let mut long = report(4, Some(2.0));
    long.missed_deadlines = 1234;
    for r in [long, report(4, None)] {
        for (x, t) in texts(&svg(&r)).iter().filter(|(x, _)| *x > rightmost_point) {
            let end = x + 0.55 * 14.0 * t.chars().count() as f64;
            assert!(end <= WIDTH as f64, "`{t}` runs to x {end:.0}");
        }
    }
    // Nothing is drawn over the plot to hold the legend.
    assert!(
        !chart.contains("opacity=\"0.8\""),
        "a legend box over the plot"
    );
}

#[test]
fn one_bar_slot_per_stage() {
    let svg = svg(&report(2, None));
    let mut bars: Vec<(f64, f64)> = elements(&svg, "rect")
        .iter()
        .filter(|r| r.contains("#1F4E9A"))
        .map(|r| (attr(r, "x").unwrap(), attr(r, "width").unwrap()))
        .collect();
    bars.sort_by(|a, b| a.0.total_cmp(&b.0));
    assert_eq!(bars.len(), STAGES.len(), "{bars:?}");
    // The stage labels are spaced as the bars are; the last slot is the last stage's,
    // so the space right of the last bar is the space left of the first.
    let texts = texts(&svg);
    let label_x = |stage: &str| {
        texts
            .iter()
            .filter(|(_, t)| t == stage)
            .map(|(x, _)| *x)
            .next_back()
            .unwrap()
    };
    let pitch = bars[1].0 - bars[0].0;
    let plot_left = label_x("queue") - pitch / 2.0;
    let plot_right = label_x("action") + pitch / 2.0;
    let left_gap = bars[0].0 - plot_left;
    let right_gap = plot_right - (bars[4].0 + bars[4].1);
    assert!(
        (left_gap - right_gap).abs() <= 3.0,
        "gaps {left_gap} and {right_gap}"
    );
    let horizontal_lines: Vec<f64> = elements(&svg, "polyline")
        .iter()
        .filter_map(|p| {
            let pts = p.split("points=\"").nth(1)?.split('"').next()?;
            let xs: Vec<f64> = pts
                .split_whitespace()
                .filter_map(|pt| pt.split(',').next()?.parse().ok())
                .collect();
            (xs.len() == 2).then(|| xs[1])
        })
        .collect();
    let mesh_right = horizontal_lines.iter().copied().fold(0.0, f64::max);
    assert!(
        (mesh_right - plot_right).abs() <= 3.0,
        "the plot ends at {mesh_right}, the last slot at {plot_right}"
    );
}

#[test]
fn the_title_names_model_pacing_and_date() {
    let open = svg(&report(2, Some(10.0)));
    let title = &texts(&open)[0].1;
    assert!(
        title.contains("tiny-model") && title.contains("open loop at 10 Hz"),
        "{title}"
    );
    let details = &texts(&open)[1].1;
    let year = details.split("started ").nth(1).unwrap();
    assert!(year.starts_with("20") && year.contains(" UTC"), "{details}");
    assert!(details.contains("2 sessions over Act"), "{details}");
    let closed = svg(&report(2, None));
    assert!(texts(&closed)[0].1.contains("closed loop"));
}

#[test]
fn p99_and_the_deadline_are_drawn_and_named() {
    let r = report(3, Some(20.0));
    let open = svg(&r);
    let labels: Vec<String> = texts(&open).into_iter().map(|(_, t)| t).collect();
    assert!(
        labels.contains(&format!("p99 {:.1} ms", r.latency_ms.p99)),
        "{labels:?}"
    );
    // One missed deadline per session (report() gives each one in open loop).
    assert!(
        labels.contains(&"deadline 50 ms".to_string())
            && labels.contains(&"missed deadlines: 3".to_string()),
        "{labels:?}"
    );
    assert!(open.contains("#DC2626"), "no deadline line");
    // Closed loop has no deadline: no line, and the legend says so.
    let closed = svg(&report(3, None));
    let labels: Vec<String> = texts(&closed).into_iter().map(|(_, t)| t).collect();
    assert!(
        !labels.iter().any(|l| l.starts_with("deadline")),
        "{labels:?}"
    );
    assert!(labels.contains(&"no deadline (closed loop)".to_string()));
    assert!(!closed.contains("#DC2626"));
    // Robot mode counts the times a robot ran out of actions; no one latency is the line.
    let mut robot = report(3, None);
    robot.pacing = Pacing::Robot { hz: 50.0 };
    robot.missed_deadlines = 2;
    let svg = svg(&robot);
    let labels: Vec<String> = texts(&svg).into_iter().map(|(_, t)| t).collect();
    assert!(
        labels.contains(&"ran out of actions: 2".to_string()),
        "{labels:?}"
    );
    assert!(!svg.contains("#DC2626"));
}

/// WCAG's relative luminance and contrast ratio.
fn contrast(c: RGBColor, background: (u8, u8, u8)) -> f64 {
    let lum = |(r, g, b): (u8, u8, u8)| {
        let ch = |v: u8| {
            let v = v as f64 / 255.0;
            if v <= 0.03928 {
                v / 12.92
            } else {
                ((v + 0.055) / 1.055).powf(2.4)
            }
        };
        0.2126 * ch(r) + 0.7152 * ch(g) + 0.0722 * ch(b)
    };
    let (a, b) = (lum((c.0, c.1, c.2)) + 0.05, lum(background) + 0.05);
    a.max(b) / a.min(b)
}

#[test]
fn every_colour_stands_out_on_white() {
    for (i, &c) in PALETTE
        .iter()
        .chain(&[DEADLINE, BARS, INK, DIM])
        .enumerate()
    {
        let ratio = contrast(c, (255, 255, 255));
        assert!(ratio >= 3.0, "colour {i} {c:?}: {ratio:.2}:1 against white");
    }
    // The sessions' colours differ, and the deadline's is none of them.
    for (i, a) in PALETTE.iter().enumerate() {
        assert!(PALETTE[i + 1..].iter().all(|b| b != a) && *a != DEADLINE);
    }
}
