use burn::tensor::{Device, Tensor, TensorData};
use std::time::Instant;
use tavr_infer::NetConfig;
fn main() {
    let n: usize = std::env::args()
        .nth(1)
        .map(|s| s.parse().expect("first argument (crop size): an integer"))
        .unwrap_or(64);
    let base: usize = std::env::args()
        .nth(2)
        .map(|s| {
            s.parse()
                .expect("second argument (base channels): an integer")
        })
        .unwrap_or(8);
    let dev = Device::flex().autodiff();
    dev.seed(1);
    let net = NetConfig::heart(base).init(&dev);
    let x: Vec<f32> = (0..n * n * n).map(|i| ((i as f32) * 0.001).sin()).collect();
    for it in 0..3 {
        let t = Instant::now();
        let xt = Tensor::<5>::from_data(TensorData::new(x.clone(), [1, 1, n, n, n]), &dev);
        let y = net.forward_with(xt, true, false);
        let t1 = t.elapsed().as_secs_f64();
        if std::env::var("NETONLY").is_ok() {
            let loss = y.powi_scalar(2).sum();
            let _g = loss.backward();
            println!(
                "net only iter {it}: fwd {t1:.2}s total {:.2}s",
                t.elapsed().as_secs_f64()
            );
            continue;
        }
        let g = tavr_infer::BsplineGrid::reference(n);
        let cp = tavr_infer::field_tensor::control_points(y, &g);
        let v = tavr_infer::field_tensor::velocity(cp, &g);
        let u = tavr_infer::field_tensor::scaling_and_squaring(v, 10);
        let t2 = t.elapsed().as_secs_f64();
        let loss = u.powi_scalar(2).sum();
        let _grads = loss.backward();
        let t3 = t.elapsed().as_secs_f64();
        println!(
            "iter {it}: net fwd {t1:.2}s head fwd {:.2}s backward {:.2}s total {t3:.2}s",
            t2 - t1,
            t3 - t2
        );
    }
}
#[allow(dead_code)]
fn unused() {}
