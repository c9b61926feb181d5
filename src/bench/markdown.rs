//! The ablation report as markdown: the machine, the matmul references, the rows table
//! and the ratios a reader looks for.

use super::matmul;
use super::Report;

fn opt(v: Option<f64>) -> String {
    v.map_or("-".into(), |x| format!("{x:.1}"))
}

/// The machine line every bench report starts with.
pub(crate) fn machine_line(m: &super::Machine) -> String {
    format!(
        "CPU: {} ({} threads); element-wise kernels {} (CPU best: {}), gemm kernel {}. Device {}, {} kernels, {}.\n",
        m.cpu, m.threads, m.kernels_isa, m.detected_isa, m.gemm_kernel, m.device, m.kernels, m.dtype
    )
}

pub fn markdown(r: &Report) -> String {
    let mut s = format!(
        "## vla-serve bench: preset `{}`, {} Acts per row, rho {}, refresh every {}, adaptor {}\n\n",
        r.preset,
        r.acts,
        r.rho,
        r.refresh_every,
        if r.adaptor_fitted {
            "fitted"
        } else {
            "none (plain two-step)"
        },
    );
    s += &machine_line(&r.machine);
    s += &format!(
        "Synthetic stream: {:.1} % of patches change per frame (target {:.0} %).\n",
        r.change_fraction_measured * 100.0,
        r.change_fraction_target * 100.0,
    );
    s += "Matmul reference (best of 30, this run):";
    for m in &r.matmul {
        s += &format!(
            " {} [{}x{}x{}] {:.1} GFLOP/s;",
            m.shape, m.m, m.k, m.n, m.gflops
        );
    }
    s += "\n\n";
    s += "| row | reuse | prefix reuse | steps | ViT ms | ViT full / reuse ms | LLM ms | LLM full / reuse ms | action ms | total ms | cycle ms | FPS | ViT GFLOP/s full / reuse | LLM GFLOP/s full / reuse | tokens recomputed ViT / LLM | action rel L2 | ViT cosine |\n";
    s += "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n";
    for row in &r.rows {
        s += &format!(
            "| {} | {} | {} | {} | {:.1} | {} / {} | {:.1} | {} / {} | {:.1} | {:.1} | {:.1} | {:.2} | {:.1} / {} | {:.1} / {} | {:.1} / {:.1} % | {:.4} | {:.4} |\n",
            row.name,
            row.reuse_mode.as_deref().unwrap_or("-"),
            if row.llm_reuse { "on" } else { "-" },
            row.steps,
            row.vit_ms,
            opt(row.vit_full_ms),
            opt(row.vit_reuse_ms),
            row.llm_ms,
            opt(row.llm_full_ms),
            opt(row.llm_reuse_ms),
            row.action_ms,
            row.total_ms,
            row.cycle_ms,
            row.fps,
            row.vit_gflops,
            opt(row.vit_reuse_gflops),
            row.llm_gflops,
            opt(row.llm_reuse_gflops),
            row.tokens_recomputed * 100.0,
            row.prefix_tokens_recomputed * 100.0,
            row.action_rel_l2,
            row.vit_cosine
        );
    }
    let find = |n: &str| r.rows.iter().find(|x| x.name == n);
    s += "\n";
    for row in r.rows.iter().filter(|x| x.reuse_mode.is_some()) {
        if let (Some(f), Some(u)) = (row.vit_full_ms, row.vit_reuse_ms) {
            s += &format!(
                "- {}: reuse-chunk ViT {:.2}x faster than its full chunks",
                row.name,
                f / u
            );
            if let (Some(f), Some(u)) = (row.llm_full_ms, row.llm_reuse_ms) {
                s += &format!(", prefix {:.2}x", f / u);
            }
            s += "\n";
        }
    }
    if let (Some(b), Some(t)) = (find("baseline"), find("two-step")) {
        s += &format!(
            "- action stage: two-step {:.2}x faster than 10 steps\n",
            b.action_ms / t.action_ms
        );
    }
    if let Some(b) = find("baseline") {
        let pct = |g: f64, shape: &str| 100.0 * g / matmul::of(&r.matmul, shape);
        s += &format!(
            "- baseline stages against the matmul reference of their shape: ViT {:.1} GFLOP/s ({:.0} %), LLM {:.1} GFLOP/s ({:.0} %), action {:.1} GFLOP/s ({:.0} %)\n",
            b.vit_gflops,
            pct(b.vit_gflops, "vit_mlp"),
            b.llm_gflops,
            pct(b.llm_gflops, "llm_mlp"),
            b.action_gflops,
            pct(b.action_gflops, "expert_mlp"),
        );
        for x in r.rows.iter().filter(|x| x.name.starts_with("both")) {
            s += &format!(
                "- {}: {:.2}x faster than baseline over its refresh cycle (action rel L2 {:.4})\n",
                x.name,
                b.cycle_ms / x.cycle_ms,
                x.action_rel_l2
            );
        }
    }
    s
}
