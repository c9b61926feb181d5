//! The error table as markdown, as `vla-serve calibrate` prints it.

use super::evaluate::HeldOutTable;

impl HeldOutTable {
    pub fn to_markdown(&self) -> String {
        let mut s = String::from("| sampler | velocity evals | held-out mean rel. L2 | held-out median rel. L2 | train mean rel. L2 |\n|---|---:|---:|---:|---:|\n");
        for r in &self.rows {
            let train = r.train_mean.map_or("-".into(), |t| format!("{t:.4}"));
            s += &format!(
                "| {} | {} | {:.4} | {:.4} | {train} |\n",
                r.sampler, r.velocity_evaluations, r.mean, r.median
            );
        }
        s += &format!("\nrelative L2 error to 10-step Euler from the same noise; {} train / {} held-out samples\n", self.train_samples, self.held_out_samples);
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calibrate::evaluate::HeldOutRow;

    #[test]
    fn rows_render_with_four_decimals_and_a_dash_without_a_train_mean() {
        let row = |sampler: &str, evals, mean, train_mean| HeldOutRow {
            sampler: sampler.into(),
            velocity_evaluations: evals,
            mean,
            median: mean / 2.0,
            train_mean,
        };
        let table = HeldOutTable {
            train_samples: 16,
            held_out_samples: 8,
            rows: vec![
                row("two-step (plain)", 2, 0.19296, Some(0.2)),
                row("euler-4", 4, 0.14656, None),
            ],
        };
        let expected = "\
| sampler | velocity evals | held-out mean rel. L2 | held-out median rel. L2 | train mean rel. L2 |
|---|---:|---:|---:|---:|
| two-step (plain) | 2 | 0.1930 | 0.0965 | 0.2000 |
| euler-4 | 4 | 0.1466 | 0.0733 | - |

relative L2 error to 10-step Euler from the same noise; 16 train / 8 held-out samples
";
        assert_eq!(table.to_markdown(), expected);
    }
}
