//! How long a readback of 120 MB (30 M words, under lavapipe's 128 MiB binding) takes, into
//! a fresh host array and into a kept one, beside a memcpy of the same bytes: the figures
//! behind `GpuContext`'s kept staging buffer (BENCHMARKS.md). It uses only the public
//! readback calls, so a copy of it runs at a commit before that buffer too.
//! `cargo run --release -p gpu --example readback_probe`

use gpu::device::{DeviceArray, GpuContext};
use std::time::Instant;

fn main() {
    let ctx = match GpuContext::open() {
        Ok(c) => c,
        Err(e) => {
            eprintln!("error: no GPU backend: {e}");
            std::process::exit(1);
        }
    };
    println!("device: {}", ctx.describe());
    let n = 30_000_000usize;
    let data: Vec<f32> = (0..n).map(|i| i as f32).collect();
    let mut array = DeviceArray::new("probe");
    if let Err(e) = array.upload(&ctx, &data) {
        eprintln!("error: upload: {e}");
        std::process::exit(1);
    }
    let seconds = |f: &mut dyn FnMut()| {
        let t = Instant::now();
        f();
        t.elapsed().as_secs_f64()
    };
    let mut kept = vec![0f32; n];
    for _ in 0..3 {
        let fresh = seconds(&mut || {
            let v: Vec<f32> = ctx.read_words(array.buffer(), n).expect("readback");
            assert_eq!(v[n - 1], data[n - 1]);
        });
        let into_kept = seconds(&mut || {
            ctx.read_words_into(array.buffer(), &mut kept)
                .expect("readback");
            assert_eq!(kept[n - 1], data[n - 1]);
        });
        println!(
            "readback of {} MB: into a fresh array {fresh:.3} s, into a kept one {into_kept:.3} s",
            n * 4 / 1_000_000
        );
    }
    let copy = seconds(&mut || kept.copy_from_slice(&data));
    println!("memcpy of the same bytes: {copy:.3} s");
}
