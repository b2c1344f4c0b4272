//! The arithmetic of the dense path: one panel of a matrix product ([`PanelJob`], with its
//! AVX-512 and AVX2 variants) and the activations on slices.

use crate::nets::Activation;

/// Outputs computed together, held in vector registers while every input is added in.
pub(super) const PANEL: usize = 32;
/// Rows computed together (each weight is read once per this many rows).
pub(super) const ROWS: usize = 8;

/// One matrix product of up to [`ROWS`] rows, split into panels of [`PANEL`] outputs that
/// may be computed on different threads ([`super::helper`] hands them out).
pub(super) struct PanelJob<'a> {
    /// The packed weights (see [`super::linear::DenseLinear`]).
    panels: &'a [f32],
    x: &'a [f32],
    input: usize,
    padded: usize,
    /// The output rows (`out_len` floats); each panel's columns are written by whichever
    /// thread computes the panel, so the writes never overlap.
    out: *mut f32,
    out_len: usize,
}

// SAFETY: shared threads only call `panel`, whose contract gives each panel to one thread at
// a time, and panels write disjoint columns of `out`.
unsafe impl Sync for PanelJob<'_> {}

impl<'a> PanelJob<'a> {
    pub(super) fn new(panels: &'a [f32], x: &'a [f32], input: usize, padded: usize, out: &'a mut [f32]) -> Self {
        Self { panels, x, input, padded, out: out.as_mut_ptr(), out_len: out.len() }
    }

    /// How many panels the product has.
    pub(super) fn panel_count(&self) -> usize {
        self.panels.len() / (self.input * PANEL).max(1)
    }

    /// Compute panel `p`: out[r][p * PANEL..][..PANEL] = sum_i x[r][i] * column_i.
    ///
    /// # Safety
    /// No other thread computes panel `p` at the same time.
    pub(super) unsafe fn panel(&self, p: usize) {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::is_x86_feature_detected as has;
            if has!("avx512f") {
                // SAFETY: the CPU supports the features the function is compiled for.
                return unsafe { self.panel_avx512(p) };
            }
            if has!("avx2") && has!("fma") {
                // SAFETY: as above.
                return unsafe { self.panel_avx2(p) };
            }
        }
        self.panel_rows::<PANEL, false>(p)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    unsafe fn panel_avx512(&self, p: usize) {
        // 32 registers of 16 floats: 8 rows of a whole panel (two each) stay in registers.
        self.panel_rows::<PANEL, true>(p)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn panel_avx2(&self, p: usize) {
        // 16 registers of 8 floats: a whole panel (4 registers a row) fits for up to 2 rows;
        // more rows would spill, so their panel is computed in tiles of half a panel
        // (measured on an AVX2 EPYC: 10 GMAC/s for 1 row with whole panels, 13 for 8 rows with
        // half panels, against 6 and 8 the other way round).
        if self.x.len() <= 2 * self.input {
            self.panel_rows::<PANEL, true>(p)
        } else {
            self.panel_rows::<{ PANEL / 2 }, true>(p)
        }
    }

    #[inline(always)]
    fn panel_rows<const W: usize, const FMA: bool>(&self, p: usize) {
        match self.x.len() / self.input.max(1) {
            1 => self.panel_of::<1, W, FMA>(p),
            2 => self.panel_of::<2, W, FMA>(p),
            3 => self.panel_of::<3, W, FMA>(p),
            4 => self.panel_of::<4, W, FMA>(p),
            5 => self.panel_of::<5, W, FMA>(p),
            6 => self.panel_of::<6, W, FMA>(p),
            7 => self.panel_of::<7, W, FMA>(p),
            _ => self.panel_of::<ROWS, W, FMA>(p),
        }
    }

    /// Panel `p` for `R` rows, in tiles of `W` outputs whose accumulators stay in registers.
    /// `FMA` fuses each multiply-add (only where the CPU has FMA: elsewhere it would be a libm
    /// call). Every output adds its inputs in the same order whatever `R` and `W` are, so a
    /// row's result does not depend on the rows beside it or on the tile width.
    #[inline(always)]
    fn panel_of<const R: usize, const W: usize, const FMA: bool>(&self, p: usize) {
        let input = self.input;
        let panel = &self.panels[p * input * PANEL..(p + 1) * input * PANEL];
        for tile in (0..PANEL).step_by(W) {
            let mut acc = [[0.0f32; W]; R];
            for (i, column) in panel.chunks_exact(PANEL).enumerate() {
                let column: &[f32; W] = column[tile..tile + W].try_into().expect("a whole tile");
                for (r, acc) in acc.iter_mut().enumerate() {
                    let xi = self.x[r * input + i];
                    for (a, w) in acc.iter_mut().zip(column) {
                        *a = if FMA { w.mul_add(xi, *a) } else { *a + w * xi };
                    }
                }
            }
            for (r, acc) in acc.iter().enumerate() {
                let start = r * self.padded + p * PANEL + tile;
                assert!(start + W <= self.out_len, "tile inside the output");
                // SAFETY: in bounds (checked above); panel p's columns are this thread's alone
                // (the contract of `panel`).
                unsafe { std::ptr::copy_nonoverlapping(acc.as_ptr(), self.out.add(start), W) };
            }
        }
    }
}

/// The activation applied in place.
pub(super) fn activate(activation: Activation, x: &mut [f32]) {
    match activation {
        Activation::Relu => x.iter_mut().for_each(|v| *v = v.max(0.0)),
        Activation::Tanh => tanh_slice(x),
    }
}

/// tanh in place, in vector registers (libm's is one call per value, a fifth of a dense step
/// at 8 rows). Absolute error below 2e-7.
pub(super) fn tanh_slice(x: &mut [f32]) {
    elementwise(x, |v| {
        // tanh |v| = 1 - 2 / (e^{2|v|} + 1): accurate in absolute terms, which is what the
        // next layer sees.
        let t = 1.0 - 2.0 / (exp_approx(2.0 * v.abs()) + 1.0);
        t.copysign(v)
    })
}

/// The logistic sigmoid 1 / (1 + e^-v) in place, in vector registers.
pub(super) fn sigmoid_slice(x: &mut [f32]) {
    elementwise(x, |v| 1.0 / (1.0 + exp_approx(-v)))
}

/// Apply `f` to every value, compiled for AVX-512 or AVX2 where the CPU has them so that the
/// loop is vectorised.
#[inline(always)]
fn elementwise(x: &mut [f32], f: impl Fn(f32) -> f32) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::is_x86_feature_detected as has;
        #[target_feature(enable = "avx512f")]
        unsafe fn avx512(x: &mut [f32], f: impl Fn(f32) -> f32) {
            x.iter_mut().for_each(|v| *v = f(*v));
        }
        #[target_feature(enable = "avx2,fma")]
        unsafe fn avx2(x: &mut [f32], f: impl Fn(f32) -> f32) {
            x.iter_mut().for_each(|v| *v = f(*v));
        }
        if has!("avx512f") {
            // SAFETY: the CPU supports the features the function is compiled for.
            return unsafe { avx512(x, f) };
        }
        if has!("avx2") && has!("fma") {
            // SAFETY: as above.
            return unsafe { avx2(x, f) };
        }
    }
    x.iter_mut().for_each(|v| *v = f(*v));
}

/// e^v for f32 without a libm call: v = n ln 2 + r with |r| <= ln 2 / 2, e^r by its degree-6
/// Taylor polynomial, times 2^n built in the exponent bits. Relative error about 2e-7; inputs
/// are clamped to the finite range.
#[inline(always)]
fn exp_approx(v: f32) -> f32 {
    let v = v.clamp(-87.0, 88.0);
    let n = (v * std::f32::consts::LOG2_E).round_ties_even();
    // ln 2 in two parts, so that v - n ln 2 stays exact.
    let r = v - n * 0.693_145_75 - n * 1.428_606_8e-6;
    let p = 1.0 + r * (1.0 + r * (0.5 + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    p * f32::from_bits(((n as i32 + 127) as u32) << 23)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vectorised_tanh_and_sigmoid_match_libm() {
        let xs: Vec<f32> = (-40_000..=40_000).map(|i| i as f32 * 5e-4).chain([-100.0, 100.0, 0.0, -0.0]).collect();
        let (mut tanh, mut sigmoid) = (xs.clone(), xs.clone());
        tanh_slice(&mut tanh);
        sigmoid_slice(&mut sigmoid);
        for ((x, t), s) in xs.iter().zip(&tanh).zip(&sigmoid) {
            assert!((t - x.tanh()).abs() < 2e-7, "tanh({x}) = {t}, libm {}", x.tanh());
            let exact = 1.0 / (1.0 + (-x).exp());
            assert!((s - exact).abs() < 2e-7, "sigmoid({x}) = {s}, libm {exact}");
        }
        let mut nan = vec![f32::NAN];
        tanh_slice(&mut nan);
        assert!(nan[0].is_nan());
    }
}
