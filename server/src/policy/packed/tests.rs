use super::*;
use crate::policy::rng::Rng;

fn naive(a: &[f32], rows: &[usize], w: &[f32], b: &[f32], k: usize, n: usize) -> Vec<f32> {
    let mut out = vec![0f32; rows.len() * n];
    for (r, &s) in rows.iter().enumerate() {
        for j in 0..n {
            let dot: f64 = (0..k).map(|kk| (a[s + kk] * w[kk * n + j]) as f64).sum();
            out[r * n + j] = dot as f32 + b[j];
        }
    }
    out
}

/// The largest element-wise difference.
fn max_abs_diff(x: &[f32], y: &[f32]) -> f32 {
    x.iter()
        .zip(y)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max)
}

#[test]
fn matches_a_naive_product_on_ragged_shapes_with_overlapping_rows() {
    let mut rng = Rng::new(7);
    // K spans several blocks with a ragged tail, N a ragged last panel, M a ragged last tile.
    for &(m, k, n) in &[(1, 5, 3), (13, 600, 70), (16, 256, 32), (9, 257, 33)] {
        let a = rng.normal_vec(m * 3 + k); // row r starts at 3r: rows overlap like im2col
        let rows: Vec<usize> = (0..m).map(|r| 3 * r).collect();
        let w = rng.normal_vec(k * n);
        let b = rng.normal_vec(n);
        let want = naive(&a, &rows, &w, &b, k, n);
        for precision in [WeightPrecision::F32, WeightPrecision::Bf16] {
            let packed = PackedMatrix::new(&w, &b, k, n, precision);
            let mut got = vec![0f32; m * n];
            packed.matmul(&a, &rows, &mut got);
            // bf16 keeps 8 significant bits: ≤ 2⁻⁹ relative per weight; the sum grows like √K.
            let tol = match precision {
                WeightPrecision::F32 => 1e-4 * (k as f32).sqrt(),
                WeightPrecision::Bf16 => 1e-2 * (k as f32).sqrt(),
            };
            let err = max_abs_diff(&got, &want);
            assert!(
                err < tol,
                "{m}×{k}×{n} {precision:?}: max error {err} ≥ {tol}"
            );
        }
    }
}

/// The tiles of every kernel this CPU has, over a K that spans two blocks.
fn tiles_with(simd: Simd, feed: Feed) -> Vec<f32> {
    let mut rng = Rng::new(1);
    let (m, k, n) = (11, 300, 32);
    let a = rng.normal_vec(m * k);
    let w = rng.normal_vec(k * n);
    let packed = PackedMatrix::new(&w, &vec![0.5; n], k, n, WeightPrecision::F32);
    let Panels::F32(panels) = &packed.panels else {
        unreachable!()
    };
    let rows: Vec<usize> = (0..m).map(|r| r * k).collect();
    let mut c = vec![0f32; m * NR];
    let mut offset = 0;
    for kb in (0..k).step_by(KC) {
        let kc = KC.min(k - kb);
        let tile = Tile {
            a: &a,
            rows: &rows,
            kb,
            kc,
            c: Dest::new(&mut c, NR),
            bias: (kb == 0).then(|| &packed.bias[..NR]),
            feed,
        };
        let (h0, h1) = (offset, offset + kc * HALF);
        tile.run([&panels[h0..h1], &panels[h1..h1 + kc * HALF]], simd);
        offset += kc * NR;
    }
    c
}

#[test]
fn the_intrinsics_and_portable_tiles_agree() {
    let stream = Feed::Stream {
        next: Prefetch::NONE,
        pass: 0,
    };
    let portable = tiles_with(Simd::Baseline, stream);
    let fast = tiles_with(Simd::detect(), stream);
    let err = max_abs_diff(&portable, &fast);
    assert!(err < 1e-3, "{err}");
    // 11 rows: groups of 4, 4, 3 when streaming, 6 and 5 when reusing the block.
    assert_eq!(
        tiles_with(Simd::detect(), Feed::Reuse),
        fast,
        "the streaming and reusing tiles differ"
    );
    #[cfg(target_arch = "x86_64")]
    if Simd::detect() == Simd::Avx512 && std::arch::is_x86_feature_detected!("avx2") {
        for feed in [stream, Feed::Reuse] {
            assert_eq!(
                tiles_with(Simd::Avx2, feed),
                fast,
                "AVX2 and AVX-512 tiles differ"
            );
        }
    }
}

#[test]
fn two_threads_give_the_one_thread_result_bit_for_bit() {
    let mut rng = Rng::new(3);
    // Five panels split 2 + 3, above the parallel threshold: a ragged last panel (through a
    // padded buffer) and whole ones (each thread writing its columns of the output in place).
    for n in [150, 160] {
        let (m, k) = (40, 520);
        assert!(m * k * n >= PARALLEL_MIN_MACS);
        let a = rng.normal_vec(m * k);
        let rows: Vec<usize> = (0..m).map(|r| r * k).collect();
        let (w, b) = (rng.normal_vec(k * n), rng.normal_vec(n));
        let packed = PackedMatrix::new(&w, &b, k, n, WeightPrecision::F32);
        let with_threads = |n_threads| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(n_threads)
                .build()
                .unwrap();
            let mut out = vec![f32::NAN; m * n];
            pool.install(|| packed.matmul(&a, &rows, &mut out));
            out
        };
        let two = with_threads(2);
        assert_eq!(with_threads(1), two, "N = {n}");
        let want = naive(&a, &rows, &w, &b, k, n);
        let err = max_abs_diff(&two, &want);
        assert!(err < 1e-3, "N = {n}: max error {err}");
    }
}

#[test]
fn bf16_rounds_to_nearest_even() {
    assert_eq!(from_bf16(to_bf16(1.0)), 1.0);
    assert_eq!(from_bf16(to_bf16(1.0 + 1.0 / 256.0)), 1.0); // tie → even
    assert_eq!(from_bf16(to_bf16(1.0 + 3.0 / 256.0)), 1.0 + 4.0 / 256.0);
    assert!(from_bf16(to_bf16(f32::NAN)).is_nan());
}

/// Over a depth that cuts K blocks in the middle, the product equals the full one whose `A` is
/// zero outside it, bit for bit (each output is still summed in order of K), on one thread and
/// split between two.
#[test]
fn a_depth_range_gives_the_full_products_bits_when_a_is_zero_outside_it() {
    let mut rng = Rng::new(3);
    // 48 × 330 × 70 multiply-adds: past PARALLEL_MIN_MACS, so two threads split the panels.
    let (m, k, n) = (48, 700, 70);
    let depth = 200..530; // starts inside the first block, ends inside the third
    let mut a = rng.normal_vec(m * k);
    for row in a.chunks_exact_mut(k) {
        row[..depth.start].fill(0.0);
        row[depth.end..].fill(0.0);
    }
    let rows: Vec<usize> = (0..m).map(|r| r * k).collect();
    let w = rng.normal_vec(k * n);
    let b = rng.normal_vec(n);
    let packed = PackedMatrix::new(&w, &b, k, n, WeightPrecision::F32);
    let mut want = vec![0f32; m * n];
    packed.matmul(&a, &rows, &mut want);
    for threads in [1, 2] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        let mut got = vec![0f32; m * n];
        pool.install(|| packed.matmul_over(&a, &rows, depth.clone(), &mut got));
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&got), bits(&want), "{threads} thread(s)");
    }
}

#[test]
fn the_passes_prefetch_the_next_block_once_in_order() {
    let start = 4096 as *const i8;
    for (bytes, passes) in [(32768, 2), (32768, 6), (12288, 7), (100, 3), (64, 200)] {
        let next = Prefetch {
            start,
            bytes,
            passes,
        };
        let mut at = 0;
        for q in 0..passes {
            let (p, len) = next.slice(q);
            assert_eq!(
                p as usize - start as usize,
                at,
                "pass {q} of {passes} starts where the last ended"
            );
            at += len;
        }
        assert_eq!(at, bytes, "{passes} passes cover the block");
    }
    assert_eq!(Prefetch::NONE.slice(0).1, 0);
}

/// Not a check: the kernel's rates on the paper U-Net's product shapes (batch 1 with guidance:
/// M = 2–16 rows; M = 256 at batch 16), weights cycled through 256 MB so they stream from memory.
/// `cargo test --release --lib stream_rates -- --ignored --nocapture`
#[test]
#[ignore]
fn stream_rates() {
    let mut rng = Rng::new(1);
    for (m, k, n) in [
        (2, 3072, 1024),
        (4, 3072, 1024),
        (8, 2560, 512),
        (16, 640, 128),
        (64, 3072, 1024),
        (256, 640, 128),
    ] {
        let count = (256 << 20) / (k * n * 4) + 1;
        let mats: Vec<PackedMatrix> = (0..count)
            .map(|_| {
                PackedMatrix::new(
                    &rng.normal_vec(k * n),
                    &vec![0.0; n],
                    k,
                    n,
                    WeightPrecision::F32,
                )
            })
            .collect();
        let a = rng.normal_vec(m * k);
        let rows: Vec<usize> = (0..m).map(|r| r * k).collect();
        let mut out = vec![0f32; m * n];
        for threads in [1, 2] {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            let best = (0..5)
                .map(|_| {
                    let t = std::time::Instant::now();
                    pool.install(|| mats.iter().for_each(|w| w.matmul(&a, &rows, &mut out)));
                    t.elapsed().as_secs_f64()
                })
                .fold(f64::MAX, f64::min);
            let (bytes, flop) = ((count * k * n * 4) as f64, (2 * count * m * k * n) as f64);
            println!(
                "M {m:3} K {k:5} N {n:5}, {threads} thread(s): {:5.1} GB/s, {:5.1} GFLOP/s",
                bytes / best / 1e9,
                flop / best / 1e9
            );
        }
    }
}

/// One core's FMA peak now (GFLOP/s): ten independent chains of 8-wide fused multiply-adds,
/// enough to cover the latency on two pipes.
#[cfg(target_arch = "x86_64")]
fn fma_peak() -> f64 {
    use std::arch::x86_64::*;
    #[target_feature(enable = "avx2,fma")]
    unsafe fn chains(steps: usize) -> f32 {
        let (b, c) = (_mm256_set1_ps(1.0), _mm256_set1_ps(1e-9));
        let mut acc = [c; 10];
        for _ in 0..steps {
            for a in acc.iter_mut() {
                *a = _mm256_fmadd_ps(*a, b, c);
                // SAFETY: an empty asm block that only claims to change the register, so the
                // chain is neither folded nor moved out of registers.
                unsafe {
                    std::arch::asm!("/* {0} */", inout(ymm_reg) * a, options(nomem, nostack))
                };
            }
        }
        let mut out = [0f32; 8];
        // SAFETY: `out` holds 8 f32s.
        unsafe {
            _mm256_storeu_ps(
                out.as_mut_ptr(),
                acc.iter().fold(c, |s, &a| _mm256_add_ps(s, a)),
            )
        };
        out[0]
    }
    let steps = 20_000_000;
    let t = std::time::Instant::now();
    // SAFETY: only called when the CPU has AVX2 and FMA.
    std::hint::black_box(unsafe { chains(steps) });
    (steps * 10 * 16) as f64 / t.elapsed().as_secs_f64() / 1e9
}

/// Not a check: one core's kernel rate on batch 16's largest products against the core's FMA
/// peak measured beside each run (the VM's clock moves; the ratio moves less).
/// `cargo test --release --lib compute_rates -- --ignored --nocapture`
#[cfg(target_arch = "x86_64")]
#[test]
#[ignore]
fn compute_rates() {
    if Simd::detect() != Simd::Avx2 && Simd::detect() != Simd::Avx512 {
        return;
    }
    let mut rng = Rng::new(1);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    for (m, k, n) in [
        (64, 3072, 1024),
        (128, 2560, 512),
        (256, 640, 128),
        (32, 384, 1024),
    ] {
        let w = PackedMatrix::new(
            &rng.normal_vec(k * n),
            &vec![0.0; n],
            k,
            n,
            WeightPrecision::F32,
        );
        let a = rng.normal_vec(m * k);
        let rows: Vec<usize> = (0..m).map(|r| r * k).collect();
        let mut out = vec![0f32; m * n];
        let reps = (2_000_000_000 / (2 * m * k * n)).max(1);
        let ratios: Vec<f64> = (0..7)
            .map(|_| {
                let peak = fma_peak();
                let t = std::time::Instant::now();
                pool.install(|| (0..reps).for_each(|_| w.matmul(&a, &rows, &mut out)));
                let rate = (2 * reps * m * k * n) as f64 / t.elapsed().as_secs_f64() / 1e9;
                rate / peak.max(fma_peak())
            })
            .collect();
        let mut sorted = ratios.clone();
        sorted.sort_by(f64::total_cmp);
        println!(
            "M {m:3} K {k:5} N {n:5}, 1 thread: {:4.1}% of the FMA peak (median of 7; best {:4.1}%)",
            100.0 * sorted[3],
            100.0 * sorted[6]
        );
    }
}
