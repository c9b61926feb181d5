use candle_core::{Device, Tensor};
use std::time::Instant;
use vla_serve::model::*;
fn main() {
    let p = Policy::load("demo", &LoadOptions::default(), &Device::Cpu).unwrap();
    let c = p.compute();
    for cams in std::env::var("CAMS")
        .unwrap_or("2,4,8,16".into())
        .split(",")
        .map(|v| v.parse::<usize>().unwrap())
    {
        let x = Tensor::randn(0f32, 1.0, (cams * 16, 768), &Device::Cpu).unwrap();
        for _ in 0..20 {
            p.vit().forward_full(c, &x, cams, None).unwrap();
        }
        let mut v: Vec<f64> = (0..std::env::var("N")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(200usize))
            .map(|_| {
                let t = Instant::now();
                p.vit().forward_full(c, &x, cams, None).unwrap();
                t.elapsed().as_secs_f64() * 1e3
            })
            .collect();
        v.sort_by(f64::total_cmp);
        println!("cams {cams:2}: {:.3} ms", v[v.len() / 2]);
    }
}
