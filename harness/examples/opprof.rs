// Throwaway: where a cpu-profile step's time goes on flex (not committed).
use burn::nn::PaddingConfig1d;
use burn::nn::conv::Conv1dConfig;
use burn::tensor::{Device, Distribution, Tensor, TensorData};
use harness::learn::net::VelocityNet;
use harness::suites::panda::model::{net_config, profile_settings};
use std::time::Instant;

fn time<F: FnMut()>(name: &str, n: usize, mut f: F) {
    f();
    let t = Instant::now();
    for _ in 0..n {
        f();
    }
    println!("{name:<40} {:8.3} ms", t.elapsed().as_secs_f64() * 1e3 / n as f64);
}

fn main() {
    let s = profile_settings("cpu").unwrap();
    let cfg = net_config(&s, false, 0);
    let ad = Device::flex().autodiff();
    let net = cfg.init(&mut <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(0), &ad);
    let b = 32;
    let obs = Tensor::<2>::random([b, cfg.obs_width()], Distribution::Uniform(-0.5, 0.5), &ad);
    let z = Tensor::<2>::random([b, cfg.flow_width()], Distribution::Uniform(-0.5, 0.5), &ad);
    let t = Tensor::<2>::random([b, 1], Distribution::Uniform(0.0, 1.0), &ad);
    let (e, u) = cfg.forward_macs();
    println!(
        "macs: encoder {e} per row, unet {u} per sample; step {:.2} GFLOP",
        6.0 * b as f64 * (e + u) as f64 / 1e9
    );
    time("encode fwd", 10, || {
        let _ = net.encode(Some(obs.clone()));
    });
    time("encode fwd+bwd", 10, || {
        let c = net.encode(Some(obs.clone())).unwrap();
        let _ = c.sum().backward();
    });
    let cond = net.encode(Some(obs.clone())).unwrap().detach();
    time("unet fwd", 10, || {
        let _ = net.velocity(z.clone(), t.clone(), Some(cond.clone()));
    });
    time("unet fwd+bwd", 10, || {
        let v = net.velocity(z.clone(), t.clone(), Some(cond.clone()));
        let _ = v.sum().backward();
    });
    for (ci, co, l) in [(10, 32, 32), (32, 32, 32), (64, 64, 16), (128, 128, 8), (256, 64, 16)] {
        let conv = Conv1dConfig::new(ci, co, 5).with_padding(PaddingConfig1d::Explicit(2, 2)).init(&ad);
        let x = Tensor::<3>::random([b, ci, l], Distribution::Uniform(-1.0, 1.0), &ad).require_grad();
        time(&format!("conv {ci}->{co} L{l} fwd+bwd"), 20, || {
            let y = conv.forward(x.clone());
            let _ = y.sum().backward();
        });
    }
    for (p, ci, co) in [(16384, 3, 32), (16384, 32, 64), (16384, 64, 128)] {
        let x = Tensor::<2>::random([p, ci], Distribution::Uniform(-1.0, 1.0), &ad).require_grad();
        let w = Tensor::<2>::random([ci, co], Distribution::Uniform(-1.0, 1.0), &ad).require_grad();
        time(&format!("matmul {p}x{ci}x{co} fwd+bwd"), 10, || {
            let y = x.clone().matmul(w.clone());
            let _ = y.sum().backward();
        });
    }
    let _ = TensorData::new(vec![0f32], [1]);
    steps();
}
pub fn steps() {
    use harness::suites::panda::model::{random_windows, time_steps};
    let s = profile_settings("cpu").unwrap();
    let cfg = net_config(&s, false, 0);
    let compute = harness::learn::Compute::default();
    let optim = s.optim(harness::core::plan::MethodName::Naive);
    let data =
        random_windows(&cfg, 64, &mut <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(1));
    time_steps(&cfg, &optim, &data, &compute, 3);
    let n = 20;
    let a = time_steps(&cfg, &optim, &data, &compute, n).as_secs_f64() / n as f64;
    let no_ema = harness::learn::train::OptimConfig { ema_decay: 0.0, ..optim.clone() };
    let b = time_steps(&cfg, &no_ema, &data, &compute, n).as_secs_f64() / n as f64;
    println!("step {:.1} ms, without EMA {:.1} ms", a * 1e3, b * 1e3);
}
