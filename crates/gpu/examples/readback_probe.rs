//! How long a readback of 120 MB (30 M words, under lavapipe's 128 MiB binding) takes, into
//! a fresh host array and into a kept one, beside a memcpy of the same bytes: the figures
//! behind `GpuContext`'s kept staging buffer (BENCHMARKS.md); then an upload of the same
//! bytes. It uses only the public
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
    // The other way: the host's time in `GpuContext::write` (wgpu's `write_buffer`, in
    // writes of WRITE_CHUNK_BYTES: copies into staging memory, the device's copies left to
    // the next submit) and in one write of the whole, and the submit that makes the
    // device's copy, against a memcpy into a kept array.
    for _ in 0..3 {
        let chunked = seconds(&mut || ctx.write(array.buffer(), &data));
        let whole = seconds(&mut || {
            ctx.queue
                .write_buffer(array.buffer(), 0, bytemuck::cast_slice(&data))
        });
        let submit = seconds(&mut || {
            ctx.submit(ctx.device.create_command_encoder(&Default::default()));
            let one: Vec<f32> = ctx.read_words(array.buffer(), 1).expect("readback");
            assert_eq!(one[0], data[0]);
        });
        let copy = seconds(&mut || kept.copy_from_slice(&data));
        println!(
            "upload of {} MB: GpuContext::write {chunked:.3} s, one write_buffer {whole:.3} s, \
             their submit and a one-word readback {submit:.3} s; memcpy into a kept array {copy:.3} s",
            n * 4 / 1_000_000
        );
    }
}
