//! Two CPU kernels with their own backward, for the places where candle's op-by-op composition moves the
//! most memory: the softmax of the suffix-vs-prefix attention (`split_softmax`) and Gemma's tanh-GELU.
//!
//! Why: in the RL update every Monte-Carlo copy of a chunk is a suffix row whose attention logits span the
//! whole prefix (51 × 867 per head at π0's sizes). Composed from candle ops — concatenate the prefix and
//! suffix logits, add the mask, max / subtract / exp / sum / divide, narrow the result apart again — each
//! step writes a tensor of that size, and backward writes as many again. The kernel reads the two logit
//! blocks where the matmuls left them, applies the block mask without materialising it, and writes the
//! probabilities once; its backward is the one-pass `p ⊙ (g − Σ g·p)`. candle's own fused `softmax_last_dim`
//! has no backward (the gradient would silently stop), so that one is used only outside training.
//! GELU: candle evaluates it with `tanhf` (→ `expm1f`), the largest scalar cost in a profile of the mid
//! model; `0.5·x·(1 + tanh u) = x·σ(2u)` needs one `expf`.
//!
//! Both run only on CPU tensors; other devices take the composed path (same results, see the tests).

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor};
use rayon::prelude::*;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

static ENABLED: AtomicBool = AtomicBool::new(true);

/// Turns the kernels off (composed candle ops everywhere) or back on, process-wide: for benchmarks that
/// time both side by side, and for bisecting a numerical difference.
pub fn set_enabled(on: bool) {
    ENABLED.store(on, Ordering::Relaxed);
}

/// Whether the kernels run for tensors on `device` with `dtype`.
pub fn active(device: &candle_core::Device, dtype: candle_core::DType) -> bool {
    ENABLED.load(Ordering::Relaxed) && device.is_cpu() && dtype == candle_core::DType::F32
}

fn contiguous_f32<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    let data = s.as_slice::<f32>()?;
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => candle_core::bail!("{what}: the kernel needs a contiguous f32 tensor"),
    }
}

/// Which keys the query rows of a cached attention may see: every valid prefix token of their own prefix
/// row, and the suffix tokens the block mask allows. Shared by every layer of one forward. Every query must
/// see at least one key (π0's block rule always lets a token see itself), so no row's softmax is empty.
#[derive(Debug, Clone)]
pub struct SuffixMask {
    /// [B_p · T_p]: prefix token j of prefix row b is real.
    pub prefix_valid: Arc<Vec<bool>>,
    /// [T_s · T_s]: suffix query i may attend suffix key j.
    pub suffix_allowed: Arc<Vec<bool>>,
    pub prefix_batch: usize,
    pub prefix_len: usize,
    pub suffix_len: usize,
}

impl SuffixMask {
    pub fn new(prefix_pad: &[Vec<bool>], inner: &[Vec<bool>]) -> Self {
        let ts = inner.len();
        Self {
            prefix_valid: Arc::new(prefix_pad.iter().flatten().copied().collect()),
            suffix_allowed: Arc::new(inner.iter().flatten().copied().collect()),
            prefix_batch: prefix_pad.len(),
            prefix_len: prefix_pad.first().map_or(0, |p| p.len()),
            suffix_len: ts,
        }
    }

    /// The same mask as an additive tensor [B_s, 1, T_s, T_p + T_s] (prefix part first), for the composed path.
    pub fn additive(&self, n: usize, device: &candle_core::Device) -> Result<Tensor> {
        let (bp, tp, ts) = (self.prefix_batch, self.prefix_len, self.suffix_len);
        let s = tp + ts;
        let mut flat = Vec::with_capacity(bp * n * ts * s);
        let val = |ok: bool| if ok { 0.0 } else { crate::attention::MASK_VALUE };
        for b in 0..bp {
            for _ in 0..n {
                for i in 0..ts {
                    flat.extend(self.prefix_valid[b * tp..(b + 1) * tp].iter().map(|&ok| val(ok)));
                    flat.extend(self.suffix_allowed[i * ts..(i + 1) * ts].iter().map(|&ok| val(ok)));
                }
            }
        }
        Tensor::from_vec(flat, (bp * n, 1, ts, s), device)
    }
}

/// The geometry of one split softmax: prefix logits `lp` [B_p, KV, n·G·T_s, T_p] (the n suffix rows of a
/// prefix row stacked, as one product against the shared cache yields them) and suffix logits `ls`
/// [B_p·n, KV, G·T_s, T_s]. A query row is (b, i, j, g, t): prefix row b, copy i < n, KV head j, group g, token t.
#[derive(Debug, Clone)]
struct Geometry {
    mask: SuffixMask,
    n: usize,
    kv: usize,
    g: usize,
}

impl Geometry {
    fn rows(&self) -> usize {
        self.mask.prefix_batch * self.n * self.kv * self.g * self.mask.suffix_len
    }
    /// For a row in `lp` order (the output's first block), its index in `ls` order, its prefix row, its token.
    #[inline]
    fn locate(&self, r: usize) -> (usize, usize, usize) {
        let ts = self.mask.suffix_len;
        let gt = self.g * ts;
        let within = r % gt; // g·T_s + t
        let t = within % ts;
        let rest = r / gt; // (b·KV + j)·n + i
        let i = rest % self.n;
        let bj = rest / self.n;
        let j = bj % self.kv;
        let b = bj / self.kv;
        let rs = ((b * self.n + i) * self.kv + j) * gt + within;
        (rs, b, t)
    }
    /// The inverse of `locate`'s first component: for each row in `ls` order, its row in `lp` order.
    fn lp_rows_by_ls(&self) -> Vec<usize> {
        let mut inv = vec![0usize; self.rows()];
        for r in 0..inv.len() {
            inv[self.locate(r).0] = r;
        }
        inv
    }
}

/// Softmax over [prefix logits | suffix logits] of every query row under the block mask. The output is
/// flat: first the prefix probabilities in `lp`'s layout, then the suffix probabilities in `ls`'s layout,
/// so both halves are contiguous views for the value products.
struct SplitSoftmax(Geometry);

impl CustomOp2 for SplitSoftmax {
    fn name(&self) -> &'static str {
        "split-softmax"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let geo = &self.0;
        let (tp, ts) = (geo.mask.prefix_len, geo.mask.suffix_len);
        let rows = geo.rows();
        let lp = contiguous_f32(s1, l1, "split softmax (prefix logits)")?;
        let ls = contiguous_f32(s2, l2, "split softmax (suffix logits)")?;
        if lp.len() != rows * tp || ls.len() != rows * ts {
            candle_core::bail!("split softmax: logits {:?} / {:?} do not match {rows} rows × ({tp} + {ts}) keys", l1.dims(), l2.dims());
        }
        let mut out = vec![0f32; rows * (tp + ts)];
        let (out_p, out_s) = out.split_at_mut(rows * tp);
        // Row statistics (max, 1/Σexp) in lp order; the prefix block is written in lp order, the suffix
        // block in ls order, each by its own parallel pass over disjoint rows.
        let stats: Vec<(f32, f32)> = (0..rows)
            .into_par_iter()
            .map(|r| {
                let (rs, b, t) = geo.locate(r);
                let pv = &geo.mask.prefix_valid[b * tp..(b + 1) * tp];
                let sa = &geo.mask.suffix_allowed[t * ts..(t + 1) * ts];
                let xp = &lp[r * tp..(r + 1) * tp];
                let xs = &ls[rs * ts..(rs + 1) * ts];
                let mut m = f32::NEG_INFINITY;
                for (x, &ok) in xp.iter().zip(pv).chain(xs.iter().zip(sa)) {
                    if ok && *x > m {
                        m = *x;
                    }
                }
                let mut sum = 0f32;
                for (x, &ok) in xp.iter().zip(pv).chain(xs.iter().zip(sa)) {
                    if ok {
                        sum += (*x - m).exp();
                    }
                }
                (m, 1.0 / sum)
            })
            .collect();
        out_p.par_chunks_mut(tp.max(1)).enumerate().for_each(|(r, o)| {
            let (_, b, _) = geo.locate(r);
            let (m, inv) = stats[r];
            let pv = &geo.mask.prefix_valid[b * tp..(b + 1) * tp];
            for ((o, x), &ok) in o.iter_mut().zip(&lp[r * tp..(r + 1) * tp]).zip(pv) {
                *o = if ok { (*x - m).exp() * inv } else { 0.0 };
            }
        });
        let ts_rows = geo.lp_rows_by_ls();
        out_s.par_chunks_mut(ts.max(1)).enumerate().for_each(|(rs, o)| {
            let r = ts_rows[rs];
            let (_, _, t) = geo.locate(r);
            let (m, inv) = stats[r];
            let sa = &geo.mask.suffix_allowed[t * ts..(t + 1) * ts];
            for ((o, x), &ok) in o.iter_mut().zip(&ls[rs * ts..(rs + 1) * ts]).zip(sa) {
                *o = if ok { (*x - m).exp() * inv } else { 0.0 };
            }
        });
        Ok((CpuStorage::F32(out), Shape::from(rows * (tp + ts))))
    }

    fn bwd(&self, lp: &Tensor, ls: &Tensor, res: &Tensor, grad_res: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let grad = res.apply_op2_no_bwd(&grad_res.contiguous()?, &SplitSoftmaxGrad(self.0.clone()))?;
        let rows = self.0.rows();
        let tp = self.0.mask.prefix_len;
        let gp = grad.narrow(0, 0, rows * tp)?.reshape(lp.dims())?;
        let gs = grad.narrow(0, rows * tp, grad.dim(0)? - rows * tp)?.reshape(ls.dims())?;
        Ok((Some(gp), Some(gs)))
    }
}

/// dL/dlogits = p ⊙ (g − Σ_keys g·p) per query row, over both blocks (masked keys have p = 0).
struct SplitSoftmaxGrad(Geometry);

impl CustomOp2 for SplitSoftmaxGrad {
    fn name(&self) -> &'static str {
        "split-softmax-grad"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let geo = &self.0;
        let (tp, ts) = (geo.mask.prefix_len, geo.mask.suffix_len);
        let rows = geo.rows();
        let p = contiguous_f32(s1, l1, "split softmax backward (probabilities)")?;
        let g = contiguous_f32(s2, l2, "split softmax backward (gradient)")?;
        if p.len() != rows * (tp + ts) || g.len() != p.len() {
            candle_core::bail!("split softmax backward: {} / {} values for {rows} rows × ({tp} + {ts})", p.len(), g.len());
        }
        let (pp, ps) = p.split_at(rows * tp);
        let (gp, gs) = g.split_at(rows * tp);
        let dots: Vec<f32> = (0..rows)
            .into_par_iter()
            .map(|r| {
                let (rs, _, _) = geo.locate(r);
                let a: f32 = pp[r * tp..(r + 1) * tp].iter().zip(&gp[r * tp..(r + 1) * tp]).map(|(p, g)| p * g).sum();
                let b: f32 = ps[rs * ts..(rs + 1) * ts].iter().zip(&gs[rs * ts..(rs + 1) * ts]).map(|(p, g)| p * g).sum();
                a + b
            })
            .collect();
        let mut out = vec![0f32; p.len()];
        let (op, os) = out.split_at_mut(rows * tp);
        op.par_chunks_mut(tp.max(1)).enumerate().for_each(|(r, o)| {
            let d = dots[r];
            for ((o, p), g) in o.iter_mut().zip(&pp[r * tp..(r + 1) * tp]).zip(&gp[r * tp..(r + 1) * tp]) {
                *o = p * (g - d);
            }
        });
        let lp_of_ls = geo.lp_rows_by_ls();
        os.par_chunks_mut(ts.max(1)).enumerate().for_each(|(rs, o)| {
            let d = dots[lp_of_ls[rs]];
            for ((o, p), g) in o.iter_mut().zip(&ps[rs * ts..(rs + 1) * ts]).zip(&gs[rs * ts..(rs + 1) * ts]) {
                *o = p * (g - d);
            }
        });
        Ok((CpuStorage::F32(out), Shape::from(p.len())))
    }
}

/// Softmax of the cached attention over [prefix keys | suffix keys] under `mask`, `n` suffix rows per prefix
/// row. `lp` [B_p, KV, n·G·T_s, T_p], `ls` [B_p·n, KV, G·T_s, T_s], both contiguous f32 on the CPU.
/// Returns the probabilities as (prefix part shaped like `lp`, suffix part shaped like `ls`).
pub fn split_softmax(lp: &Tensor, ls: &Tensor, mask: &SuffixMask, n: usize, kv: usize, g: usize) -> Result<(Tensor, Tensor)> {
    let geo = Geometry { mask: mask.clone(), n, kv, g };
    let rows = geo.rows();
    let tp = mask.prefix_len;
    let p = lp.contiguous()?.apply_op2(&ls.contiguous()?, SplitSoftmax(geo))?;
    let pp = p.narrow(0, 0, rows * tp)?.reshape(lp.dims())?;
    let ps = p.narrow(0, rows * tp, rows * mask.suffix_len)?.reshape(ls.dims())?;
    Ok((pp, ps))
}

const GELU_K: f32 = 0.797_884_6; // √(2/π)
const GELU_C: f32 = 0.044_715;

/// tanh-GELU as `x·σ(2u)`, u = √(2/π)(x + 0.044715x³): one `expf` per element instead of `tanhf`.
struct GeluTanh;

#[inline]
fn sigmoid_2u(x: f32) -> f32 {
    let u = GELU_K * (x + GELU_C * x * x * x);
    1.0 / (1.0 + (-2.0 * u).exp())
}

impl CustomOp1 for GeluTanh {
    fn name(&self) -> &'static str {
        "gelu-tanh"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s, l, "gelu")?;
        let mut out = vec![0f32; x.len()];
        out.par_chunks_mut(4096).zip(x.par_chunks(4096)).for_each(|(o, x)| {
            for (o, &x) in o.iter_mut().zip(x) {
                *o = x * sigmoid_2u(x);
            }
        });
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }
    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(arg.contiguous()?.apply_op2_no_bwd(&grad_res.contiguous()?, &GeluTanhGrad)?))
    }
}

/// d/dx [x·σ(2u)] = σ + x·σ(1 − σ)·2u′, u′ = √(2/π)(1 + 3·0.044715x²); times the incoming gradient.
struct GeluTanhGrad;

impl CustomOp2 for GeluTanhGrad {
    fn name(&self) -> &'static str {
        "gelu-tanh-grad"
    }
    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s1, l1, "gelu backward (input)")?;
        let g = contiguous_f32(s2, l2, "gelu backward (gradient)")?;
        if x.len() != g.len() {
            candle_core::bail!("gelu backward: {} inputs, {} gradients", x.len(), g.len());
        }
        let mut out = vec![0f32; x.len()];
        out.par_chunks_mut(4096).zip(x.par_chunks(4096).zip(g.par_chunks(4096))).for_each(|(o, (x, g))| {
            for ((o, &x), &g) in o.iter_mut().zip(x).zip(g) {
                let s = sigmoid_2u(x);
                let du = 2.0 * GELU_K * (1.0 + 3.0 * GELU_C * x * x);
                *o = g * (s + x * s * (1.0 - s) * du);
            }
        });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

/// tanh-GELU with a backward: the one-`expf` kernel on CPU f32, candle's `gelu` elsewhere.
pub fn gelu_tanh(x: &Tensor) -> Result<Tensor> {
    if active(x.device(), x.dtype()) {
        x.contiguous()?.apply_op1(GeluTanh)
    } else {
        x.gelu()
    }
}
