//! The load test's report as Markdown: the summary table, the server's stage means and
//! the per-session rows.

use super::report::{Pacing, Report};

impl Report {
    pub fn markdown(&self) -> String {
        use std::fmt::Write;
        let mut s = String::new();
        let l = &self.latency_ms;
        let _ = writeln!(
            s,
            "## vla-load: {} sessions, {}, {} on `{}`, {:.1} s\n",
            self.sessions, self.mode, self.transport, self.model, self.wall_s
        );
        let _ = writeln!(s, "| metric | value |\n|---|---|");
        let _ = writeln!(s, "| requests (ok) | {} ({}) |", self.requests, self.ok);
        let _ = writeln!(s, "| total FPS | {:.2} |", self.total_fps);
        let _ = writeln!(
            s,
            "| client latency p50 / p90 / p95 / p99 / max | {:.1} / {:.1} / {:.1} / {:.1} / {:.1} ms |",
            l.p50, l.p90, l.p95, l.p99, l.max
        );
        let _ = writeln!(
            s,
            "| server batch size (mean per request) / batch wait | {:.2} / {:.2} ms |",
            self.mean_batch_size, self.server_mean_ms["batch_wait"]
        );
        let _ = writeln!(
            s,
            "| chunks full / reuse | {} / {} (reuse chunks recompute {:.0} % of tokens) |",
            self.full_chunks,
            self.reuse_chunks,
            self.reuse_token_ratio * 100.0
        );
        let _ = writeln!(s, "| {} | {} |", self.deadline_row(), self.missed_text());
        for (status, j) in &self.boundary_jump {
            let _ = writeln!(
                s,
                "| boundary jump ({status}) p50 / p99 / max | {:.4} / {:.4} / {:.4} |",
                j.p50, j.p99, j.max
            );
        }
        let errors: Vec<String> = self
            .errors
            .iter()
            .map(|(k, v)| format!("{k}: {v}"))
            .collect();
        let errors = if errors.is_empty() {
            "none".to_string()
        } else {
            errors.join(", ")
        };
        let _ = writeln!(s, "| errors | {errors} |");
        let _ = writeln!(s, "\n| server stage | mean ms |\n|---|---|");
        for stage in ["queue", "decode", "vit", "llm", "action", "total"] {
            let _ = writeln!(s, "| {stage} | {:.2} |", self.server_mean_ms[stage]);
        }
        let _ = writeln!(
            s,
            "\n| session | requests | ok | FPS | missed |\n|---|---|---|---|---|"
        );
        for p in &self.per_session {
            let missed = match self.pacing {
                Pacing::Closed => "–".to_string(),
                _ => p.missed_deadlines.to_string(),
            };
            let _ = writeln!(
                s,
                "| {} | {} | {} | {:.2} | {missed} |",
                p.session, p.requests, p.ok, p.fps
            );
        }
        s
    }

    /// What a missed deadline is under this run's pacing.
    fn deadline_row(&self) -> String {
        match self.pacing {
            Pacing::Closed => "missed deadlines".into(),
            Pacing::Open { hz } => format!(
                "missed deadlines (chunk later than the {:.0} ms tick at {hz} Hz)",
                1e3 / hz
            ),
            Pacing::Robot { .. } => "missed deadlines (robot ran out of actions)".into(),
        }
    }

    /// The missed deadlines, or why there are none to count.
    pub fn missed_text(&self) -> String {
        match self.pacing {
            Pacing::Closed => "no deadline (closed loop)".into(),
            _ => self.missed_deadlines.to_string(),
        }
    }
}
