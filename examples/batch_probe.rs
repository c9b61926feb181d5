use candle_core::Device;
use std::time::Instant;
use vla_serve::model::*;

fn main() {
    let model = std::env::args().nth(1).unwrap_or("demo".into());
    let p = Policy::load(&model, &LoadOptions::default(), &Device::Cpu).unwrap();
    let m = p.metadata();
    let size = m.image_size;
    let frames: Vec<Vec<u8>> = (0..16)
        .map(|i| {
            (0..size * size * 3)
                .map(|j| ((j * 7 + i * 13) % 251) as u8)
                .collect()
        })
        .collect();
    let state = vec![0.1f32; m.state_dim.min(4)];
    let opts = InferOptions {
        reuse: None,
        seed: Some(1),
        ..Default::default()
    };
    for b in std::env::var("BATCHES")
        .unwrap_or("1,2,4,8,16".into())
        .split(",")
        .map(|v| v.parse::<usize>().unwrap())
    {
        let mut sessions: Vec<ReuseState> = (0..b).map(|_| ReuseState::new()).collect();
        let obs: Vec<Observation> = (0..b)
            .map(|i| Observation {
                images: m
                    .cameras
                    .iter()
                    .map(|c| {
                        (
                            c.as_str(),
                            ImageView::new(size, size, &frames[i], c).unwrap(),
                        )
                    })
                    .collect(),
                state: &state,
                prompt: "pick up the red cube",
            })
            .collect();
        let mut times = vec![];
        let mut stages = vec![];
        for _ in 0..std::env::var("ITERS")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(40)
        {
            let mut items: Vec<BatchItem> = sessions
                .iter_mut()
                .zip(&obs)
                .map(|(s, o)| BatchItem {
                    session: s,
                    obs: o,
                    opts: &opts,
                })
                .collect();
            let t = Instant::now();
            let out = p.infer_batch(&mut items);
            times.push(t.elapsed().as_secs_f64() * 1e3);
            let o = out[0].as_ref().unwrap();
            stages.push((
                o.timings.vit.as_secs_f64() * 1e3,
                o.timings.llm.as_secs_f64() * 1e3,
                o.timings.action.as_secs_f64() * 1e3,
            ));
        }
        times.sort_by(f64::total_cmp);
        let med = times[times.len() / 2];
        stages.sort_by(|a, b| (a.0 + a.1 + a.2).total_cmp(&(b.0 + b.1 + b.2)));
        let s = stages[stages.len() / 2];
        if b == 1 {
            let mut s = ReuseState::new();
            let o = p.infer(&mut s, &obs[0], &opts).unwrap();
            println!(
                "image {size} tokens {} prompt tokens {} image_tokens {:?} cfg vision {:?}",
                o.reuse.tokens_total,
                o.prompt_tokens,
                o.image_tokens.dims(),
                p.config().vision
            );
        }
        println!(
            "batch {b:2}: {med:.2} ms ({:.2} ms/request)  vit {:.2} llm {:.2} action {:.2}",
            med / b as f64,
            s.0,
            s.1,
            s.2
        );
    }
}
