//! The wgpu device: one adapter, one queue, the compute pipelines compiled once, and the
//! helpers the solver and the backend use to move data and launch kernels.
//!
//! Precision: the device computes in f32 (WGSL's portable float; Metal has no f64). The host
//! keeps f64 where f32 is not enough: the pressure accumulates in f64 across the refinement
//! passes of the solve, and each pass's residual is taken in f64 (`pcg.rs`). Reductions on
//! the device are pairwise (workgroup trees), so their rounding error grows with log2(n),
//! not n.

pub mod backend;
pub mod density;
pub mod detached;
pub mod divergence;
pub mod gradient;
pub mod list;
pub mod operator;
pub mod pcg;
pub mod ppe;
pub mod shaders;
pub mod shifting;
pub mod viscosity;

use shaders::{KernelSource, MAX_GROUPS_X, WORKGROUP};
pub use sim_core::case::{DeviceOperator, SpmvLayout};
use std::collections::HashMap;
use std::sync::{Arc, OnceLock};
use thiserror::Error;

#[derive(Clone, Debug, Error, PartialEq)]
pub enum GpuError {
    #[error("no GPU adapter found (wgpu saw no Vulkan, Metal or DX12 device; on Linux install a driver, or Mesa's software driver: `apt-get install mesa-vulkan-drivers libvulkan1`)")]
    NoAdapter,
    #[error("the GPU adapter {adapter} refused a device: {reason}")]
    NoDevice { adapter: String, reason: String },
    #[error("the {what} needs {bytes} bytes in one buffer, more than this device's storage-buffer limit of {limit} bytes")]
    TooLarge {
        what: &'static str,
        bytes: u64,
        limit: u64,
    },
    #[error("the device ran out of memory allocating the {what}: {reason}")]
    OutOfMemory { what: &'static str, reason: String },
    #[error("device error: {0}")]
    Device(String),
    #[error("the GPU backend cannot run this case: {0}")]
    Unsupported(String),
}

/// Launch parameters of a kernel (the `Params` uniform of `shaders.rs`).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Params {
    pub n: u32,
    pub a: u32,
    pub b: u32,
    pub c: u32,
    pub f: [f32; 4],
}

impl Params {
    pub fn n(n: usize) -> Self {
        Self {
            n: n as u32,
            ..Default::default()
        }
    }
    pub fn with_a(mut self, a: u32) -> Self {
        self.a = a;
        self
    }
    pub fn with_b(mut self, b: u32) -> Self {
        self.b = b;
        self
    }
    pub fn with_c(mut self, c: u32) -> Self {
        self.c = c;
        self
    }
    pub fn with_f0(mut self, f: f32) -> Self {
        self.f[0] = f;
        self
    }
}

/// A device, its queue and the compiled kernels.
pub struct GpuContext {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub adapter_info: wgpu::AdapterInfo,
    pub limits: wgpu::Limits,
    pipelines: HashMap<&'static str, wgpu::ComputePipeline>,
    /// Bytes written to the device and read back from it since it opened: every upload
    /// (kernel parameters included) and every readback, the traffic of the host link that
    /// a step pays whatever the device's own speed ([`GpuContext::transferred`]).
    transferred_bytes: [std::sync::atomic::AtomicU64; 2],
    /// Nanoseconds the host spent in the device's hands since it opened: inside
    /// [`GpuContext::submit`] (with the wait for its work where
    /// [`GpuContext::set_sync_submits`] asks for it) and waiting for a readback or a timed
    /// launch. A stage's wall time less its share of this is the host's own work
    /// ([`GpuContext::device_wait_s`]).
    device_wait_ns: std::sync::atomic::AtomicU64,
    /// Whether [`GpuContext::submit`] waits for its work ([`GpuContext::set_sync_submits`]).
    sync_submits: std::sync::atomic::AtomicBool,
    /// The staging buffer of every readback, kept between calls (see [`READBACK_CHUNK_BYTES`]).
    readback: std::sync::Mutex<Option<wgpu::Buffer>>,
}

/// Readbacks pass through one mappable staging buffer kept between calls, in chunks of at
/// most this many bytes, so it holds at most 64 MiB of host memory. A staging buffer created
/// for each readback cost more than the copy: on lavapipe 120 MB came back into a kept host
/// array in 0.11-0.21 s through a fresh one and 0.03 s through a kept one (a plain memcpy:
/// 0.014 s; `cargo run --release -p gpu --example readback_probe`), and a driver's
/// allocation of mappable memory is slow on a GPU too.
pub const READBACK_CHUNK_BYTES: u64 = 64 << 20;

/// Uploads go to the device in writes of at most this many bytes. wgpu stages each write
/// in memory of its own: a small one is placed in memory it keeps from earlier writes, a
/// large one gets a fresh allocation, whose pages the host then faults in one by one. On
/// lavapipe 120 MB went up in 0.080 s as one write and in 0.013-0.016 s as writes of
/// 1-32 MiB, the time of a memcpy (`cargo run --release -p gpu --example readback_probe`).
pub const WRITE_CHUNK_BYTES: usize = 16 << 20;

/// Copies between host arrays and wgpu's staging memory of at least this many bytes are
/// split over the threads ([`copy_on_threads`]); smaller ones are one `memcpy`.
pub const PARALLEL_COPY_BYTES: usize = 1 << 20;

/// Pieces of the readbacks' copies on all threads.
const COPY_PIECE_BYTES: usize = 256 << 10;

/// Pieces of a large upload, each one `write_buffer` from a thread of its own.
const WRITE_PIECE_BYTES: usize = 1 << 20;

/// `dst.copy_from_slice(src)` on all threads, in pieces of 256 KiB: the staging copies of
/// uploads and readbacks were one thread's memcpy each, a part of the step's host work that
/// did not divide over the threads. On lavapipe, two threads, 120 MB back into a kept array
/// took 0.029-0.041 s before and 0.015-0.016 s after, up 0.009-0.010 and 0.007 s
/// (`readback_probe`; BENCHMARKS.md, "The staging copies on all threads").
fn copy_on_threads(dst: &mut [u8], src: &[u8]) {
    use rayon::prelude::*;
    if src.len() < PARALLEL_COPY_BYTES {
        dst.copy_from_slice(src);
        return;
    }
    dst.par_chunks_mut(COPY_PIECE_BYTES)
        .zip(src.par_chunks(COPY_PIECE_BYTES))
        .for_each(|(d, s)| d.copy_from_slice(s));
}

/// Bytes that crossed between host and device ([`GpuContext::transferred`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Transferred {
    pub to_device_bytes: u64,
    pub to_host_bytes: u64,
}

impl std::ops::Sub for Transferred {
    type Output = Transferred;
    fn sub(self, earlier: Transferred) -> Transferred {
        Transferred {
            to_device_bytes: self.to_device_bytes - earlier.to_device_bytes,
            to_host_bytes: self.to_host_bytes - earlier.to_host_bytes,
        }
    }
}

/// One device per process: adapters are slow to open (lavapipe compiles every pipeline with
/// LLVM), and tests and systems share it.
static SHARED: OnceLock<Result<Arc<GpuContext>, GpuError>> = OnceLock::new();

impl GpuContext {
    /// The process's device, opened on first use.
    pub fn shared() -> Result<Arc<GpuContext>, GpuError> {
        SHARED.get_or_init(|| Self::open().map(Arc::new)).clone()
    }

    /// Open the highest-performance adapter (a discrete GPU before an integrated one, before
    /// a software rasteriser) and compile the kernels.
    pub fn open() -> Result<Self, GpuError> {
        let instance =
            wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
        let adapter = pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
            power_preference: wgpu::PowerPreference::HighPerformance,
            force_fallback_adapter: false,
            compatible_surface: None,
        }))
        .map_err(|_| GpuError::NoAdapter)?;
        let adapter_info = adapter.get_info();
        // Ask for everything the adapter allows: buffer sizes are the limit on particle count.
        let limits = adapter.limits();
        // f64 in shaders where the adapter has it (Vulkan and DX12 GPUs mostly do, Metal
        // does not): the refinement's residual then runs on the device (`pcg.rs`).
        let features = adapter.features() & wgpu::Features::SHADER_F64;
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("isph"),
            required_features: features,
            required_limits: limits.clone(),
            ..Default::default()
        }))
        .map_err(|e| GpuError::NoDevice {
            adapter: adapter_info.name.clone(),
            reason: e.to_string(),
        })?;
        // A kernel that binds more storage buffers than the adapter allows is left out (the
        // device assembly binds 9; the WebGPU minimum, and some DX12 hardware, is 8): the
        // code that needs it reports that instead ([`GpuContext::has_kernel`]).
        let mut pipelines = HashMap::new();
        // The f64 kernels likewise where the adapter has no f64.
        let has_f64 = features.contains(wgpu::Features::SHADER_F64);
        for k in shaders::ALL {
            if k.storage_buffers() <= limits.max_storage_buffers_per_shader_stage
                && (has_f64 || !k.needs_f64())
            {
                pipelines.insert(k.name, compile(&device, k));
            }
        }
        Ok(Self {
            device,
            queue,
            adapter_info,
            limits,
            pipelines,
            transferred_bytes: Default::default(),
            device_wait_ns: Default::default(),
            sync_submits: Default::default(),
            readback: Default::default(),
        })
    }

    /// Bytes written to the device and read back since it opened (one count for the whole
    /// process's device: take differences around what is measured).
    pub fn transferred(&self) -> Transferred {
        use std::sync::atomic::Ordering::Relaxed;
        Transferred {
            to_device_bytes: self.transferred_bytes[0].load(Relaxed),
            to_host_bytes: self.transferred_bytes[1].load(Relaxed),
        }
    }

    /// Seconds the host has spent inside submits and readback waits since the device opened
    /// (one count for the whole process: take differences around what is measured).
    pub fn device_wait_s(&self) -> f64 {
        self.device_wait_ns
            .load(std::sync::atomic::Ordering::Relaxed) as f64
            * 1e-9
    }

    fn count_wait(&self, since: std::time::Instant) {
        let ns = since.elapsed().as_nanos() as u64;
        self.device_wait_ns
            .fetch_add(ns, std::sync::atomic::Ordering::Relaxed);
    }

    /// Make every [`GpuContext::submit`] wait for its work to finish (`true`), or return at
    /// once, the work overlapping what the host does next (`false`, the default). Waiting
    /// separates the device's time from the host's in [`GpuContext::device_wait_s`]: on a
    /// software adapter (lavapipe) the device's work runs on the host's own cores, so
    /// without it the two overlap and slow each other, and the host's share of a stage's
    /// time means nothing. The total is the same either way there (28,830 fluid particles:
    /// 194.7 against 194.1 µs per particle-step, the second from `gpu_bench` at 5568bbd,
    /// before it made them wait).
    pub fn set_sync_submits(&self, on: bool) {
        self.sync_submits
            .store(on, std::sync::atomic::Ordering::Relaxed);
    }

    /// Submit one encoder's commands, the time counted in [`GpuContext::device_wait_s`].
    pub fn submit(&self, enc: wgpu::CommandEncoder) {
        let start = std::time::Instant::now();
        let index = self.queue.submit([enc.finish()]);
        if self.sync_submits.load(std::sync::atomic::Ordering::Relaxed) {
            // A failed wait surfaces at the next readback, which waits again.
            let _ = self.device.poll(wgpu::PollType::Wait {
                submission_index: Some(index),
                timeout: None,
            });
        }
        self.count_wait(start);
    }

    /// Count `bytes` written to the device by a path that does not go through
    /// [`GpuContext::write`] (a buffer created with its contents).
    pub fn count_upload(&self, bytes: usize) {
        self.transferred_bytes[0].fetch_add(bytes as u64, std::sync::atomic::Ordering::Relaxed);
    }

    /// Write `data` at the start of `buffer`, counted in [`GpuContext::transferred`], in
    /// writes of at most [`WRITE_CHUNK_BYTES`].
    pub fn write<T: bytemuck::Pod>(&self, buffer: &wgpu::Buffer, data: &[T]) {
        let bytes: &[u8] = bytemuck::cast_slice(data);
        self.count_upload(bytes.len());
        for (c, part) in bytes.chunks(WRITE_CHUNK_BYTES).enumerate() {
            let offset = (c * WRITE_CHUNK_BYTES) as u64;
            if part.len() < PARALLEL_COPY_BYTES {
                self.queue.write_buffer(buffer, offset, part);
                continue;
            }
            // A large write goes as pieces written from all threads: `write_buffer` copies
            // into its staging memory on the calling thread before it takes the queue's
            // lock, so the pieces' copies run side by side. They are disjoint, and all are
            // queued before this returns, so the order of writes is kept.
            use rayon::prelude::*;
            part.par_chunks(WRITE_PIECE_BYTES)
                .enumerate()
                .for_each(|(k, piece)| {
                    let at = offset + (k * WRITE_PIECE_BYTES) as u64;
                    self.queue.write_buffer(buffer, at, piece);
                });
        }
    }

    /// "name (driver, backend)" of the adapter, for logs and benchmark records.
    pub fn describe(&self) -> String {
        format!(
            "{} ({} {}, {:?}, {:?})",
            self.adapter_info.name,
            self.adapter_info.driver,
            self.adapter_info.driver_info,
            self.adapter_info.backend,
            self.adapter_info.device_type
        )
    }

    /// Whether the adapter is a software rasteriser (lavapipe/llvmpipe): its timings prove
    /// correctness only.
    pub fn is_software(&self) -> bool {
        self.adapter_info.device_type == wgpu::DeviceType::Cpu
    }

    pub fn pipeline(&self, name: &str) -> &wgpu::ComputePipeline {
        &self.pipelines[name]
    }

    /// Whether the device has f64 in shaders (`SHADER_F64`), and so the refinement's
    /// f64 kernels.
    pub fn has_f64(&self) -> bool {
        self.device.features().contains(wgpu::Features::SHADER_F64)
    }

    /// Whether kernel `name` was compiled for this adapter (see [`GpuContext::open`]).
    pub fn has_kernel(&self, name: &str) -> bool {
        self.pipelines.contains_key(name)
    }

    /// Largest storage buffer one binding may hold, bytes.
    pub fn max_binding_bytes(&self) -> u64 {
        self.limits
            .max_storage_buffer_binding_size
            .min(self.limits.max_buffer_size)
    }

    pub fn uniform(&self, p: Params) -> wgpu::Buffer {
        use wgpu::util::DeviceExt;
        self.count_upload(std::mem::size_of::<Params>());
        self.device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("params"),
                contents: bytemuck::bytes_of(&p),
                usage: wgpu::BufferUsages::UNIFORM,
            })
    }

    /// Bind group of `kernel`: binding 0 the parameters, then `buffers` in order.
    pub fn bind(
        &self,
        kernel: &str,
        params: &wgpu::Buffer,
        buffers: &[View<'_>],
    ) -> wgpu::BindGroup {
        let layout = self.pipeline(kernel).get_bind_group_layout(0);
        let mut entries = vec![wgpu::BindGroupEntry {
            binding: 0,
            resource: params.as_entire_binding(),
        }];
        for (k, v) in buffers.iter().enumerate() {
            entries.push(wgpu::BindGroupEntry {
                binding: k as u32 + 1,
                resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                    buffer: v.buffer,
                    offset: 0,
                    size: Some(v.size),
                }),
            });
        }
        self.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(kernel),
            layout: &layout,
            entries: &entries,
        })
    }

    /// Copy `len` 32-bit words of `src` back to the host.
    pub fn read_words<T: bytemuck::Pod>(
        &self,
        src: &wgpu::Buffer,
        len: usize,
    ) -> Result<Vec<T>, GpuError> {
        let mut out = vec![T::zeroed(); len];
        self.read_words_into(src, &mut out)?;
        Ok(out)
    }

    /// Copy the first `out.len()` 32-bit words of `src` into `out`: a caller that keeps its
    /// array between steps (the neighbour list) reads back without a fresh allocation.
    pub fn read_words_into<T: bytemuck::Pod>(
        &self,
        src: &wgpu::Buffer,
        out: &mut [T],
    ) -> Result<(), GpuError> {
        let mut one_word = [0u8; 4];
        let bytes: &mut [u8] = if out.is_empty() {
            // An empty read still reads (and counts) one word, as the device's arrays hold one.
            &mut one_word
        } else {
            bytemuck::cast_slice_mut(out)
        };
        self.read_bytes_into(src, bytes)
    }

    /// Read the first `out.len()` bytes of `src` (a multiple of 4) through the kept staging
    /// buffer, [`READBACK_CHUNK_BYTES`] at a time.
    fn read_bytes_into(&self, src: &wgpu::Buffer, out: &mut [u8]) -> Result<(), GpuError> {
        let total = out.len() as u64;
        self.transferred_bytes[1].fetch_add(total, std::sync::atomic::Ordering::Relaxed);
        let chunk = total.min(READBACK_CHUNK_BYTES);
        let mut kept = self
            .readback
            .lock()
            .map_err(|_| GpuError::Device("the readback buffer's lock is poisoned".into()))?;
        if kept.as_ref().is_none_or(|b| b.size() < chunk) {
            // Grown by half again at least, as the device arrays are, up to the chunk.
            let old = kept.as_ref().map_or(0, |b| b.size());
            let size = chunk.max((old + old / 2).min(READBACK_CHUNK_BYTES));
            *kept = Some(self.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("readback"),
                size,
                usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            }));
        }
        let staging = kept.as_ref().expect("a staging buffer");
        for (c, part) in out.chunks_mut(READBACK_CHUNK_BYTES as usize).enumerate() {
            let (offset, len) = (c as u64 * READBACK_CHUNK_BYTES, part.len() as u64);
            let mut enc = self.device.create_command_encoder(&Default::default());
            enc.copy_buffer_to_buffer(src, offset, staging, 0, len);
            self.submit(enc);
            let slice = staging.slice(..len);
            let (tx, rx) = std::sync::mpsc::channel();
            slice.map_async(wgpu::MapMode::Read, move |r| {
                let _ = tx.send(r);
            });
            let waited = std::time::Instant::now();
            self.device
                .poll(wgpu::PollType::Wait {
                    submission_index: None,
                    timeout: None,
                })
                .map_err(|e| GpuError::Device(e.to_string()))?;
            rx.recv()
                .map_err(|e| GpuError::Device(e.to_string()))?
                .map_err(|e| GpuError::Device(e.to_string()))?;
            self.count_wait(waited);
            copy_on_threads(part, &slice.get_mapped_range());
            staging.unmap();
        }
        Ok(())
    }
}

fn compile(device: &wgpu::Device, k: &KernelSource) -> wgpu::ComputePipeline {
    let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
        label: Some(k.name),
        source: wgpu::ShaderSource::Wgsl(shaders::source(k).into()),
    });
    device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
        label: Some(k.name),
        layout: None,
        module: &module,
        entry_point: Some("main"),
        compilation_options: Default::default(),
        cache: None,
    })
}

/// A buffer bound with its logical size (`arrayLength` in the kernel sees this length).
#[derive(Clone, Copy)]
pub struct View<'a> {
    pub buffer: &'a wgpu::Buffer,
    pub size: std::num::NonZeroU64,
}

/// A device array that grows and is reused: buffers are created once and kept between steps
/// while the problem fits them.
pub struct DeviceArray {
    pub what: &'static str,
    pub buffer: Option<wgpu::Buffer>,
    pub capacity_words: usize,
    pub len_words: usize,
}

impl DeviceArray {
    pub fn new(what: &'static str) -> Self {
        Self {
            what,
            buffer: None,
            capacity_words: 0,
            len_words: 0,
        }
    }

    /// Make room for `len` words (at least one, a binding may not be empty), growing by
    /// half again so a slowly growing system does not reallocate every step.
    pub fn reserve(&mut self, ctx: &GpuContext, len: usize) -> Result<(), GpuError> {
        let len = len.max(1);
        self.len_words = len;
        if self.buffer.is_some() && len <= self.capacity_words {
            return Ok(());
        }
        let words = if self.buffer.is_some() {
            len + len / 2
        } else {
            len
        };
        let limit = ctx.max_binding_bytes();
        let bytes = (len * 4) as u64;
        if bytes > limit {
            return Err(GpuError::TooLarge {
                what: self.what,
                bytes,
                limit,
            });
        }
        let words = words.min((limit / 4) as usize);
        let scope = ctx.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let buffer = ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(self.what),
            size: (words * 4) as u64,
            usage: wgpu::BufferUsages::STORAGE
                | wgpu::BufferUsages::COPY_DST
                | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        });
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(GpuError::OutOfMemory {
                what: self.what,
                reason: e.to_string(),
            });
        }
        self.buffer = Some(buffer);
        self.capacity_words = words;
        Ok(())
    }

    /// Reserve and write `data` (32-bit words).
    pub fn upload<T: bytemuck::Pod>(
        &mut self,
        ctx: &GpuContext,
        data: &[T],
    ) -> Result<(), GpuError> {
        self.reserve(ctx, data.len())?;
        if !data.is_empty() {
            ctx.write(self.buffer(), data);
        }
        Ok(())
    }

    /// Reserve `len` f64 values (two words each) and write `data` as it is (not converted
    /// to f32, as [`DeviceArray::upload_f64`] does).
    pub fn upload_f64_exact(&mut self, ctx: &GpuContext, data: &[f64]) -> Result<(), GpuError> {
        self.reserve(ctx, 2 * data.len())?;
        if !data.is_empty() {
            ctx.write(self.buffer(), data);
        }
        Ok(())
    }

    /// Reserve `len` words and set them to zero on the device (nothing crosses the link).
    pub fn zero(&mut self, ctx: &GpuContext, len: usize) -> Result<(), GpuError> {
        self.reserve(ctx, len)?;
        let mut enc = ctx.device.create_command_encoder(&Default::default());
        enc.clear_buffer(self.buffer(), 0, Some((self.len_words * 4) as u64));
        ctx.submit(enc);
        Ok(())
    }

    /// Converted to f32 on all host threads: the matrix values are the bulk of every
    /// step's upload (75 per row in 3D), and a serial conversion of a 30 M-particle matrix
    /// alone would take seconds.
    pub fn upload_f64(&mut self, ctx: &GpuContext, data: &[f64]) -> Result<(), GpuError> {
        use rayon::prelude::*;
        let v: Vec<f32> = data.par_iter().map(|&x| x as f32).collect();
        self.upload(ctx, &v)
    }

    pub fn upload_usize(&mut self, ctx: &GpuContext, data: &[usize]) -> Result<(), GpuError> {
        use rayon::prelude::*;
        let v: Vec<u32> = data.par_iter().map(|&x| x as u32).collect();
        self.upload(ctx, &v)
    }

    pub fn buffer(&self) -> &wgpu::Buffer {
        self.buffer.as_ref().expect("reserved before use")
    }

    /// A second handle on the same device buffer, for a reader that must not copy it (the
    /// solve's operator reading the backend's resident neighbour list). It holds the buffer
    /// alive; a write or a reallocation through the owner is what the reader then sees, so
    /// a reader takes a fresh handle for each use.
    pub fn share(&self) -> DeviceArray {
        DeviceArray {
            what: self.what,
            buffer: self.buffer.clone(),
            capacity_words: self.capacity_words,
            len_words: self.len_words,
        }
    }

    pub fn view(&self) -> View<'_> {
        View {
            buffer: self.buffer(),
            size: std::num::NonZeroU64::new((self.len_words.max(1) * 4) as u64).expect("non-zero"),
        }
    }

    pub fn bytes(&self) -> usize {
        self.capacity_words * 4
    }
}

/// A sparse matrix on the device, split into row blocks so that no block's arrays exceed one
/// storage binding (Vulkan allows at most 4 GiB per binding: about 13 M 3D particles' worth
/// of nonzeros). Stored in one of three layouts ([`SpmvLayout`]): CSR, with one thread or
/// 8 threads per row in the product, or sliced ELL (SELL-32), whose blocks start on slice
/// boundaries. Each block's row (or slice) starts count from the block's first stored entry.
pub struct DeviceMatrix {
    blocks: Vec<MatrixBlock>,
    block_count: usize,
    /// The layout the next [`DeviceMatrix::upload`] writes and [`DeviceMatrix::spmv`] reads.
    pub layout: SpmvLayout,
    /// Cap on the stored entries of one block (default: what one binding holds); tests lower
    /// it to exercise the splitting.
    pub max_block_nonzeros: Option<usize>,
    /// Entries stored by the last upload (nonzeros plus the sliced layout's padding).
    stored_entries: usize,
}

/// One row block of a CSR matrix for a kernel to fill: rows [row0, row0 + rows), their
/// starts (relative to the block's first entry), and the columns and values to write.
pub struct CsrBlockViews<'a> {
    pub row0: usize,
    pub rows: usize,
    pub rs: View<'a>,
    pub col: View<'a>,
    pub val: View<'a>,
}

struct MatrixBlock {
    row0: usize,
    rows: usize,
    /// Row starts (CSR) or slice starts (sliced ELL), relative to the block.
    rs: DeviceArray,
    col: DeviceArray,
    val: DeviceArray,
}

impl Default for DeviceMatrix {
    fn default() -> Self {
        Self::new()
    }
}

impl DeviceMatrix {
    pub fn new() -> Self {
        Self {
            blocks: Vec::new(),
            block_count: 0,
            layout: SpmvLayout::Csr,
            max_block_nonzeros: None,
            stored_entries: 0,
        }
    }

    pub fn with_layout(layout: SpmvLayout) -> Self {
        Self {
            layout,
            ..Self::new()
        }
    }

    pub fn block_count(&self) -> usize {
        self.block_count
    }

    /// Entries the last upload stored: the nonzeros, plus the padding of the sliced layout.
    pub fn stored_entries(&self) -> usize {
        self.stored_entries
    }

    /// Rows a block grows by: one row, or one slice for the sliced layout (blocks must start
    /// on slice boundaries).
    fn row_unit(&self) -> usize {
        match self.layout {
            SpmvLayout::SlicedEll => shaders::SELL_SLICE,
            SpmvLayout::Csr | SpmvLayout::VectorCsr => 1,
        }
    }

    /// Entries stored for rows [r0, r1) (one unit of rows): their nonzeros, or the unit's
    /// rows times its longest row for the sliced layout.
    fn unit_entries(&self, a: &sim_core::linalg::CsrMatrix, r0: usize, r1: usize) -> usize {
        match self.layout {
            SpmvLayout::SlicedEll => {
                let longest = (r0..r1)
                    .map(|r| a.row_start[r + 1] - a.row_start[r])
                    .max()
                    .unwrap_or(0);
                shaders::SELL_SLICE * longest
            }
            SpmvLayout::Csr | SpmvLayout::VectorCsr => a.row_start[r1] - a.row_start[r0],
        }
    }

    /// Row blocks [r0, r1) of a matrix of `rows` rows, grown a unit of rows at a time
    /// while their stored entries (`entries(r0, r1)` for one unit) fit the cap and their
    /// row starts one binding: (r0, r1, stored entries). An empty matrix is one empty block.
    fn plan_blocks(
        &self,
        ctx: &GpuContext,
        rows: usize,
        entries: impl Fn(usize, usize) -> usize,
    ) -> Result<Vec<(usize, usize, usize)>, GpuError> {
        let limit_words = (ctx.max_binding_bytes() / 4) as usize;
        let cap = self
            .max_block_nonzeros
            .unwrap_or(limit_words)
            .min(limit_words)
            .max(1);
        let unit = self.row_unit();
        let mut plan = Vec::new();
        let mut r0 = 0;
        while r0 < rows || (rows == 0 && plan.is_empty()) {
            let (mut r1, mut stored) = (r0, 0);
            while r1 < rows {
                let next = (r1 + unit).min(rows);
                let more = entries(r1, next);
                if stored + more > cap || next - r0 + 2 > limit_words {
                    break;
                }
                stored += more;
                r1 = next;
            }
            if r1 == r0 && rows > 0 {
                let next = (r0 + unit).min(rows);
                return Err(GpuError::TooLarge {
                    what: "matrix row",
                    bytes: (entries(r0, next) * 4) as u64,
                    limit: (cap * 4) as u64,
                });
            }
            plan.push((r0, r1, stored));
            r0 = r1;
            if rows == 0 {
                break;
            }
        }
        Ok(plan)
    }

    /// Block `k` of the matrix, made if the matrix has had fewer, set to rows [r0, r1).
    fn block_mut(&mut self, k: usize, r0: usize, r1: usize) -> &mut MatrixBlock {
        if self.blocks.len() <= k {
            self.blocks.push(MatrixBlock {
                row0: 0,
                rows: 0,
                rs: DeviceArray::new("matrix row starts"),
                col: DeviceArray::new("matrix columns"),
                val: DeviceArray::new("matrix values"),
            });
        }
        let b = &mut self.blocks[k];
        b.row0 = r0;
        b.rows = r1 - r0;
        b
    }

    pub fn upload(
        &mut self,
        ctx: &GpuContext,
        a: &sim_core::linalg::CsrMatrix,
    ) -> Result<(), GpuError> {
        let plan = self.plan_blocks(ctx, a.rows, |r0, r1| self.unit_entries(a, r0, r1))?;
        let layout = self.layout;
        let mut stored = 0;
        for (k, &(r0, r1, entries)) in plan.iter().enumerate() {
            let b = self.block_mut(k, r0, r1);
            match layout {
                SpmvLayout::Csr | SpmvLayout::VectorCsr => {
                    use rayon::prelude::*;
                    let (k0, k1) = (a.row_start[r0], a.row_start[r1]);
                    let rs: Vec<u32> = a.row_start[r0..=r1]
                        .par_iter()
                        .map(|&k| (k - k0) as u32)
                        .collect();
                    b.rs.upload(ctx, &rs)?;
                    b.col.upload(ctx, &a.col[k0..k1])?;
                    b.val.upload_f64(ctx, &a.val[k0..k1])?;
                }
                SpmvLayout::SlicedEll => {
                    let (ss, col, val) = sliced_ell(a, r0, r1);
                    debug_assert_eq!(col.len(), entries);
                    b.rs.upload(ctx, &ss)?;
                    b.col.upload(ctx, &col)?;
                    b.val.upload(ctx, &val)?;
                }
            }
            stored += entries;
        }
        self.block_count = plan.len();
        self.stored_entries = stored;
        Ok(())
    }

    /// Make room for a CSR matrix whose rows start at `row_start` (rows + 1 entries) and
    /// upload its row starts, for a kernel that writes the columns and values on the
    /// device ([`operator::MatrixFreeOperator::assemble`]): the row blocks to fill.
    pub fn reserve_csr(
        &mut self,
        ctx: &GpuContext,
        row_start: &[u32],
    ) -> Result<Vec<CsrBlockViews<'_>>, GpuError> {
        self.reserve_csr_from(ctx, row_start, None)
    }

    /// As [`DeviceMatrix::reserve_csr`], where `on_device` holds the same row starts on the
    /// device already: a matrix of one block copies them there (nothing crosses the link);
    /// one of several blocks, whose starts count from each block's first entry, uploads them.
    pub fn reserve_csr_from(
        &mut self,
        ctx: &GpuContext,
        row_start: &[u32],
        on_device: Option<&DeviceArray>,
    ) -> Result<Vec<CsrBlockViews<'_>>, GpuError> {
        self.layout = SpmvLayout::Csr;
        let rows = row_start.len().saturating_sub(1);
        let entries = |r0: usize, r1: usize| (row_start[r1] - row_start[r0]) as usize;
        let plan = self.plan_blocks(ctx, rows, entries)?;
        let copied = on_device.filter(|d| plan.len() == 1 && d.len_words > rows);
        let mut stored = 0;
        for (k, &(r0, r1, n)) in plan.iter().enumerate() {
            let b = self.block_mut(k, r0, r1);
            if let Some(d) = copied {
                b.rs.reserve(ctx, rows + 1)?;
                let mut enc = ctx.device.create_command_encoder(&Default::default());
                enc.copy_buffer_to_buffer(d.buffer(), 0, b.rs.buffer(), 0, 4 * (rows as u64 + 1));
                ctx.submit(enc);
            } else {
                let k0 = row_start[r0];
                let rs: Vec<u32> = row_start[r0..=r1].iter().map(|&s| s - k0).collect();
                b.rs.upload(ctx, &rs)?;
            }
            b.col.reserve(ctx, n)?;
            b.val.reserve(ctx, n)?;
            stored += n;
        }
        self.block_count = plan.len();
        self.stored_entries = stored;
        Ok(self.blocks[..self.block_count]
            .iter()
            .map(|b| CsrBlockViews {
                row0: b.row0,
                rows: b.rows,
                rs: b.rs.view(),
                col: b.col.view(),
                val: b.val.view(),
            })
            .collect())
    }

    /// y = A x: one launch per block.
    pub fn spmv(&self, ctx: &GpuContext, x: View<'_>, y: View<'_>) -> Vec<(Launch, wgpu::Buffer)> {
        let (kernel, threads_per_row) = match self.layout {
            SpmvLayout::Csr => ("spmv", 1),
            SpmvLayout::SlicedEll => ("spmv_sell", 1),
            SpmvLayout::VectorCsr => ("spmv_vector", shaders::VECTOR_CSR_LANES),
        };
        self.blocks[..self.block_count]
            .iter()
            .map(|b| {
                Launch::over(
                    ctx,
                    kernel,
                    Params::n(b.rows).with_c(b.row0 as u32),
                    &[b.rs.view(), b.col.view(), b.val.view(), x, y],
                    b.rows * threads_per_row,
                )
            })
            .collect()
    }

    /// The launches of d = 1 / diag(A) (kernel `inverse_diagonal`; 0 where the diagonal is
    /// not positive) of this CSR matrix, one per row block. None for the sliced layout.
    pub fn inverse_diagonal(
        &self,
        ctx: &GpuContext,
        d: View<'_>,
    ) -> Option<Vec<(Launch, wgpu::Buffer)>> {
        if self.layout == SpmvLayout::SlicedEll {
            return None;
        }
        let launches = self.blocks[..self.block_count]
            .iter()
            .map(|b| {
                Launch::over(
                    ctx,
                    "inverse_diagonal",
                    Params::n(b.rows).with_c(b.row0 as u32),
                    &[b.rs.view(), b.col.view(), b.val.view(), d],
                    b.rows,
                )
            })
            .collect();
        Some(launches)
    }

    /// The launches of r = b - A x in f64 (kernel `residual_f64`) for this CSR matrix with
    /// its diagonal `diag` in f64, one per row block. None for the sliced layout.
    pub fn residual_f64(
        &self,
        ctx: &GpuContext,
        [diag, x, b, r]: [View<'_>; 4],
    ) -> Option<Vec<(Launch, wgpu::Buffer)>> {
        if self.layout == SpmvLayout::SlicedEll {
            return None;
        }
        let launches = self.blocks[..self.block_count]
            .iter()
            .map(|blk| {
                Launch::over(
                    ctx,
                    "residual_f64",
                    Params::n(blk.rows).with_c(blk.row0 as u32),
                    &[blk.rs.view(), blk.col.view(), blk.val.view(), diag, x, b, r],
                    blk.rows,
                )
            })
            .collect();
        Some(launches)
    }

    /// The launches of the level-1 Galerkin product (kernel `galerkin_level1`) of this CSR
    /// matrix, one per row block, into `out` (`shaders::GALERKIN_WIDTH` slots of two words
    /// per coarse row): `parent` is the cell of each row, `child_start` and `child` each
    /// cell's rows, `cell` each cell's three coordinates. None for the sliced layout (no
    /// row starts to read).
    pub fn galerkin_level1(
        &self,
        ctx: &GpuContext,
        cells: usize,
        [parent, child_start, child, cell]: [View<'_>; 4],
        out: View<'_>,
    ) -> Option<Vec<(Launch, wgpu::Buffer)>> {
        if self.layout == SpmvLayout::SlicedEll {
            return None;
        }
        // 64 threads per workgroup (see the kernel), folded into two axes as `groups_for`.
        let g = cells.max(1).div_ceil(64) as u64;
        let groups = if g <= MAX_GROUPS_X as u64 {
            (g as u32, 1)
        } else {
            (MAX_GROUPS_X, g.div_ceil(MAX_GROUPS_X as u64) as u32)
        };
        let launches = self.blocks[..self.block_count]
            .iter()
            .enumerate()
            .map(|(k, b)| {
                Launch::with_groups(
                    ctx,
                    "galerkin_level1",
                    Params::n(cells)
                        .with_a(b.row0 as u32)
                        .with_b(b.rows as u32)
                        .with_c(u32::from(k == 0)),
                    &[
                        b.rs.view(),
                        b.col.view(),
                        b.val.view(),
                        parent,
                        child_start,
                        child,
                        cell,
                        out,
                    ],
                    groups,
                )
            })
            .collect();
        Some(launches)
    }

    pub fn bytes(&self) -> usize {
        self.blocks
            .iter()
            .map(|b| b.rs.bytes() + b.col.bytes() + b.val.bytes())
            .sum()
    }
}

/// Rows [r0, r1) of `a` (r0 on a slice boundary) as SELL-32 arrays: slice starts relative to
/// the block, then columns and f32 values, each slice column-major and padded to its longest
/// row with column 0 and value 0. The last slice is padded to 32 rows.
pub fn sliced_ell(
    a: &sim_core::linalg::CsrMatrix,
    r0: usize,
    r1: usize,
) -> (Vec<u32>, Vec<u32>, Vec<f32>) {
    use rayon::prelude::*;
    const C: usize = shaders::SELL_SLICE;
    let slices = (r1 - r0).div_ceil(C);
    let rows_of = |s: usize| (r0 + s * C)..(r0 + (s + 1) * C).min(r1);
    let longest: Vec<usize> = (0..slices)
        .into_par_iter()
        .map(|s| {
            rows_of(s)
                .map(|r| a.row_start[r + 1] - a.row_start[r])
                .max()
                .unwrap_or(0)
        })
        .collect();
    let mut starts = Vec::with_capacity(slices + 1);
    starts.push(0u32);
    for w in &longest {
        starts.push(starts.last().copied().unwrap_or(0) + (C * w) as u32);
    }
    let total = *starts.last().unwrap_or(&0) as usize;
    let mut col = vec![0u32; total];
    let mut val = vec![0f32; total];
    // Each slice's own stretch of the two arrays, filled in parallel.
    let mut pieces = Vec::with_capacity(slices);
    let (mut col_rest, mut val_rest) = (&mut col[..], &mut val[..]);
    for w in &longest {
        let (c, cr) = col_rest.split_at_mut(C * w);
        let (v, vr) = val_rest.split_at_mut(C * w);
        pieces.push((c, v));
        (col_rest, val_rest) = (cr, vr);
    }
    pieces.into_par_iter().enumerate().for_each(|(s, (c, v))| {
        for (lane, r) in rows_of(s).enumerate() {
            for (j, k) in (a.row_start[r]..a.row_start[r + 1]).enumerate() {
                c[j * C + lane] = a.col[k];
                v[j * C + lane] = a.val[k] as f32;
            }
        }
    });
    (starts, col, val)
}

/// One recorded kernel launch: replayed every iteration without re-creating anything.
pub struct Launch {
    pub kernel: &'static str,
    pub bind_group: wgpu::BindGroup,
    pub groups: (u32, u32),
}

impl Launch {
    /// A launch over `threads` threads (one per row or element).
    pub fn over(
        ctx: &GpuContext,
        kernel: &'static str,
        params: Params,
        buffers: &[View<'_>],
        threads: usize,
    ) -> (Self, wgpu::Buffer) {
        Self::with_groups(ctx, kernel, params, buffers, groups_for(threads))
    }

    /// A launch of exactly `groups` workgroups (reductions, one-thread kernels).
    pub fn groups(
        ctx: &GpuContext,
        kernel: &'static str,
        params: Params,
        buffers: &[View<'_>],
        groups: u32,
    ) -> (Self, wgpu::Buffer) {
        Self::with_groups(ctx, kernel, params, buffers, (groups, 1))
    }

    /// The launch and its uniform buffer (which must outlive it).
    fn with_groups(
        ctx: &GpuContext,
        kernel: &'static str,
        params: Params,
        buffers: &[View<'_>],
        groups: (u32, u32),
    ) -> (Self, wgpu::Buffer) {
        let u = ctx.uniform(params);
        let bind_group = ctx.bind(kernel, &u, buffers);
        (
            Self {
                kernel,
                bind_group,
                groups,
            },
            u,
        )
    }
}

/// Workgroups for one thread per item, folded into two axes (see `shaders.rs`).
pub fn groups_for(threads: usize) -> (u32, u32) {
    let g = (threads.max(1) as u64).div_ceil(WORKGROUP as u64);
    if g <= MAX_GROUPS_X as u64 {
        (g as u32, 1)
    } else {
        (MAX_GROUPS_X, g.div_ceil(MAX_GROUPS_X as u64) as u32)
    }
}

/// Record launches into one compute pass.
pub fn encode(ctx: &GpuContext, pass: &mut wgpu::ComputePass<'_>, launches: &[Launch]) {
    for l in launches {
        pass.set_pipeline(ctx.pipeline(l.kernel));
        pass.set_bind_group(0, &l.bind_group, &[]);
        pass.dispatch_workgroups(l.groups.0, l.groups.1, 1);
    }
}

/// Append `f(0)`, ..., `f(n - 1)` to `out` as bits, 32 a word (bit i % 32 of word i / 32,
/// the layout the kernels test: the neighbour search's wants, the particles' kinds, the
/// free-surface flags), on all threads.
pub fn pack_bits(out: &mut Vec<u32>, n: usize, f: impl Fn(usize) -> bool + Sync) {
    use rayon::prelude::*;
    out.par_extend((0..n.div_ceil(32)).into_par_iter().map(|w| {
        (32 * w..(32 * w + 32).min(n)).fold(0u32, |bits, i| bits | (u32::from(f(i)) << (i % 32)))
    }));
}

/// The launches that index `n` particles by one bit each (`bits`, 32 particles a word;
/// kernel [`shaders::FLUID_INDEX`] twice with [`shaders::SCAN`] between): `ones` gets the
/// particles whose bit is 1 in the particles' order (rank to particle), `zeros` the others,
/// and `groups` (one word per 256 particles) the workgroups' counts. The pair stages index
/// the fluid particles so; the PPE operator, its unknowns.
pub fn bit_index_launches(
    ctx: &GpuContext,
    n: usize,
    [bits, groups, ones, zeros]: [View<'_>; 4],
) -> Vec<(Launch, wgpu::Buffer)> {
    let group_count = n.div_ceil(shaders::WORKGROUP as usize);
    let views = [bits, groups, ones, zeros];
    vec![
        Launch::over(ctx, "fluid_index", Params::n(n), &views, n),
        Launch::groups(ctx, "scan", Params::n(group_count), &[groups], 1),
        Launch::over(ctx, "fluid_index", Params::n(n).with_a(1), &views, n),
    ]
}

/// Record `launches` into one compute pass and submit them without waiting: what the queue
/// runs after them (a later submission, a readback) sees their results.
pub fn submit_launches(ctx: &GpuContext, launches: &[Launch]) {
    let mut enc = ctx.device.create_command_encoder(&Default::default());
    {
        let mut pass = enc.begin_compute_pass(&Default::default());
        encode(ctx, &mut pass, launches);
    }
    ctx.submit(enc);
}

/// Run `launches` `repeats` times in one submission and wait: seconds of device time per
/// repeat, as the host sees it (includes one submission and wait).
pub fn time_launches(
    ctx: &GpuContext,
    launches: &[Launch],
    repeats: usize,
) -> Result<f64, GpuError> {
    let start = std::time::Instant::now();
    let mut enc = ctx.device.create_command_encoder(&Default::default());
    {
        let mut pass = enc.begin_compute_pass(&Default::default());
        for _ in 0..repeats.max(1) {
            encode(ctx, &mut pass, launches);
        }
    }
    ctx.submit(enc);
    let waited = std::time::Instant::now();
    ctx.device
        .poll(wgpu::PollType::Wait {
            submission_index: None,
            timeout: None,
        })
        .map_err(|e| GpuError::Device(e.to_string()))?;
    ctx.count_wait(waited);
    Ok(start.elapsed().as_secs_f64() / repeats.max(1) as f64)
}
