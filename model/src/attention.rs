//! π0's attention rules: the block mask, RoPE positions, and the two ways of running one shared attention —
//! jointly over prefix + suffix tokens, or suffix-only against a prefix KV cache with N suffix rows per
//! cached prefix row (the cache is shared, never copied or appended to).

use crate::kernels::split_softmax;
pub use crate::kernels::SuffixMask;
use crate::layers::softmax_last;
use candle_core::{Device, Result, Tensor, D};

/// Finite "minus infinity" of openpi/big_vision. With −∞ a fully masked row becomes NaN, and the NaN
/// reaches V in the next layer (0·NaN = NaN); with this value such a row is a harmless uniform softmax.
pub const MASK_VALUE: f32 = -2.381_976_3e38;

/// big_vision's rule: query i may attend key j iff `cumsum(ar)[j] <= cumsum(ar)[i]` and both are valid.
/// `pad[b][i]`: token i of batch row b is real; `ar[i]`: token i starts a new causal block.
/// Returns `mask[b][i][j]`.
pub fn make_attn_mask(pad: &[Vec<bool>], ar: &[bool]) -> Vec<Vec<Vec<bool>>> {
    let mut cum = Vec::with_capacity(ar.len());
    let mut c = 0usize;
    for &a in ar {
        c += a as usize;
        cum.push(c);
    }
    pad.iter()
        .map(|p| {
            assert_eq!(p.len(), ar.len(), "pad and ar must have the same length");
            (0..ar.len()).map(|i| (0..ar.len()).map(|j| cum[j] <= cum[i] && p[i] && p[j]).collect()).collect()
        })
        .collect()
}

/// RoPE positions skip padding: `cumsum(pad) − 1` (so a padded token shares its predecessor's position).
pub fn positions_from_pad(pad: &[bool], offset: i64) -> Vec<i64> {
    let mut c = 0i64;
    pad.iter()
        .map(|&p| {
            c += p as i64;
            offset + c - 1
        })
        .collect()
}

/// Boolean mask [B][Tq][Tk] → additive f32 tensor [B, 1, Tq, Tk] (0 or `MASK_VALUE`).
pub fn additive_mask(mask: &[Vec<Vec<bool>>], device: &Device) -> Result<Tensor> {
    let b = mask.len();
    let tq = mask.first().map_or(0, |m| m.len());
    let tk = mask.first().and_then(|m| m.first()).map_or(0, |r| r.len());
    let flat: Vec<f32> = mask.iter().flatten().flatten().map(|&m| if m { 0.0 } else { MASK_VALUE }).collect();
    Tensor::from_vec(flat, (b, 1, tq, tk), device)
}

/// cos/sin tables for rotate-half RoPE, gathered per batch row from integer positions, computed in f32
/// (bf16 tables round positions above 256). Shape [B, 1, T, head_dim/2], ready to broadcast over heads.
#[derive(Debug, Clone)]
pub struct Rope {
    pub cos: Tensor,
    pub sin: Tensor,
}

impl Rope {
    pub fn new(positions: &[Vec<i64>], head_dim: usize, theta: f64, device: &Device) -> Result<Self> {
        let half = head_dim / 2;
        let b = positions.len();
        let t = positions.first().map_or(0, |p| p.len());
        let inv_freq: Vec<f64> = (0..half).map(|i| theta.powf(-(2.0 * i as f64) / head_dim as f64)).collect();
        let mut cos = Vec::with_capacity(b * t * half);
        let mut sin = Vec::with_capacity(b * t * half);
        for row in positions {
            for &p in row {
                for f in &inv_freq {
                    // The angle is formed in f32 as openpi does (positions are exact integers in f32).
                    let a = p as f32 * *f as f32;
                    cos.push(a.cos());
                    sin.push(a.sin());
                }
            }
        }
        Ok(Self { cos: Tensor::from_vec(cos, (b, 1, t, half), device)?, sin: Tensor::from_vec(sin, (b, 1, t, half), device)? })
    }

    /// Repeats each batch row `n` times (rows of one prefix share the suffix positions).
    pub fn repeat_rows(&self, n: usize) -> Result<Self> {
        if n == 1 {
            return Ok(self.clone());
        }
        let rep = |x: &Tensor| -> Result<Tensor> {
            let (b, one, t, h) = x.dims4()?;
            x.unsqueeze(1)?.broadcast_as((b, n, one, t, h))?.reshape((b * n, one, t, h))
        };
        Ok(Self { cos: rep(&self.cos)?, sin: rep(&self.sin)? })
    }

    /// x: [B, heads, T, head_dim] → rotated, `[x1·cos − x2·sin, x2·cos + x1·sin]`.
    pub fn apply(&self, x: &Tensor) -> Result<Tensor> {
        let hd = x.dim(D::Minus1)?;
        let half = hd / 2;
        let x1 = x.narrow(D::Minus1, 0, half)?;
        let x2 = x.narrow(D::Minus1, half, half)?;
        let a = (x1.broadcast_mul(&self.cos)? - x2.broadcast_mul(&self.sin)?)?;
        let b = (x2.broadcast_mul(&self.cos)? + x1.broadcast_mul(&self.sin)?)?;
        Tensor::cat(&[a, b], D::Minus1)
    }
}

/// Grouped-query view: q [B, H, T, d] → [B, KV, G·T, d] (H = KV·G), so that one batched product per
/// KV head serves all of its query heads and K/V are never repeated.
fn group_queries(q: &Tensor, kv_heads: usize) -> Result<Tensor> {
    let (b, h, t, d) = q.dims4()?;
    q.contiguous()?.reshape((b, kv_heads, (h / kv_heads) * t, d))
}

fn ungroup(o: &Tensor, heads: usize) -> Result<Tensor> {
    // [B, KV, G·T, d] → [B, T, H·d]
    let (b, _kv, gt, d) = o.dims4()?;
    let kv = o.dim(1)?;
    let t = gt * kv / heads;
    o.reshape((b, heads, t, d))?.transpose(1, 2)?.reshape((b, t, heads * d))
}

/// Full attention over one token sequence (all experts' tokens concatenated).
/// q [B,H,T,d] (already scaled), k/v [B,KV,S,d], mask [B,1,T,S] additive. Returns [B, T, H·d].
pub fn joint_attention(q: &Tensor, k: &Tensor, v: &Tensor, mask: &Tensor) -> Result<Tensor> {
    let (b, h, t, _d) = q.dims4()?;
    let kv = k.dim(1)?;
    let s = k.dim(2)?;
    let qg = group_queries(q, kv)?;
    let logits = qg.matmul(&k.t()?)?; // [B, KV, G·T, S]
    let logits = logits.reshape((b, kv, h / kv, t, s))?.broadcast_add(&mask.unsqueeze(1)?)?;
    let p = softmax_last(&logits.reshape((b, kv, (h / kv) * t, s))?)?;
    ungroup(&p.matmul(&v.contiguous()?)?, h)
}

/// Post-RoPE keys and values of the prefix for one layer: [B_p, KV, T_p, d].
#[derive(Debug, Clone)]
pub struct LayerCache {
    pub k: Tensor,
    pub v: Tensor,
}

/// q [B_p·n, H, T_s, d] → [B_p, KV, n·G·T_s, d]: all n suffix rows of one prefix row stacked, so that one
/// product per KV head against the shared cache serves them all.
fn stack_copies(q: &Tensor, bp: usize, n: usize, kv: usize) -> Result<Tensor> {
    let (_, h, ts, d) = q.dims4()?;
    q.contiguous()?.reshape((bp, n, kv, (h / kv) * ts, d))?.transpose(1, 2)?.contiguous()?.reshape((bp, kv, n * (h / kv) * ts, d))
}

/// The inverse of [`stack_copies`]: [B_p, KV, n·G·T_s, d] → [B_p·n, KV, G·T_s, d].
fn unstack_copies(o: &Tensor, n: usize) -> Result<Tensor> {
    let (bp, kv, ngt, d) = o.dims4()?;
    o.reshape((bp, kv, n, ngt / n, d))?.transpose(1, 2)?.contiguous()?.reshape((bp * n, kv, ngt / n, d))
}

/// Suffix attention against a prefix cache, with `n = B_s / B_p` suffix rows per prefix row (row r of the
/// suffix belongs to prefix row r / n). q [B_s,H,T_s,d] (scaled), k/v [B_s,KV,T_s,d]. Returns [B_s, T_s, H·d].
/// On CPU f32 the softmax is the fused [`split_softmax`] kernel; elsewhere the composed reference below.
pub fn cached_attention(q: &Tensor, k: &Tensor, v: &Tensor, cache: &LayerCache, mask: &SuffixMask) -> Result<Tensor> {
    if !crate::kernels::active(q.device(), q.dtype()) {
        let n = q.dim(0)? / cache.k.dim(0)?.max(1);
        return cached_attention_composed(q, k, v, cache, &mask.additive(n, q.device())?);
    }
    let (bs, h, ts, _) = q.dims4()?;
    let (bp, kv, tp, _) = cache.k.dims4()?;
    if bs % bp != 0 || mask.prefix_batch != bp || mask.prefix_len != tp || mask.suffix_len != ts {
        candle_core::bail!(
            "suffix batch {bs} × {ts} tokens against a cached prefix of {bp} × {tp}: the mask is for {} × {} and {} suffix tokens",
            mask.prefix_batch,
            mask.prefix_len,
            mask.suffix_len
        );
    }
    let n = bs / bp;
    let g = h / kv;
    let qp = stack_copies(q, bp, n, kv)?;
    let lp = qp.matmul(&cache.k.t()?)?; // [B_p, KV, n·G·T_s, T_p]
    let ls = group_queries(q, kv)?.matmul(&k.t()?)?; // [B_s, KV, G·T_s, T_s]
    let (pp, ps) = split_softmax(&lp, &ls, mask, n, kv, g)?;
    let op = pp.matmul(&cache.v.contiguous()?)?; // [B_p, KV, n·G·T_s, d]
    let op = unstack_copies(&op, n)?;
    let os = ps.matmul(&v.contiguous()?)?;
    ungroup(&(op + os)?, h)
}

/// [`cached_attention`] composed from candle ops under an additive mask [B_s,1,T_s,T_p+T_s] (prefix part
/// first): the reference the fused kernel is tested against, and the path on devices without the kernel.
pub fn cached_attention_composed(q: &Tensor, k: &Tensor, v: &Tensor, cache: &LayerCache, mask: &Tensor) -> Result<Tensor> {
    let (bs, h, ts, _) = q.dims4()?;
    let (bp, kv, tp, _) = cache.k.dims4()?;
    if bs % bp != 0 {
        candle_core::bail!("suffix batch {bs} is not a multiple of the cached prefix batch {bp}");
    }
    let n = bs / bp;
    let g = h / kv;
    let qp = stack_copies(q, bp, n, kv)?;
    let lp = qp.matmul(&cache.k.t()?)?; // [B_p, KV, n·G·T_s, T_p]
    let lp = unstack_copies(&lp, n)?;
    let qs = group_queries(q, kv)?;
    let ls = qs.matmul(&k.t()?)?; // [B_s, KV, G·T_s, T_s]
    let logits = Tensor::cat(&[lp, ls], D::Minus1)?;
    let logits = logits.reshape((bs, kv, g, ts, tp + ts))?.broadcast_add(&mask.unsqueeze(1)?)?;
    let p = softmax_last(&logits.reshape((bs, kv, g * ts, tp + ts))?)?;
    let pp = p.narrow(D::Minus1, 0, tp)?;
    let ps = p.narrow(D::Minus1, tp, ts)?;
    let pp = stack_copies(&pp, bp, n, kv)?;
    let op = pp.matmul(&cache.v.contiguous()?)?; // [B_p, KV, n·G·T_s, d]
    let op = unstack_copies(&op, n)?;
    let os = ps.contiguous()?.matmul(&v.contiguous()?)?;
    ungroup(&(op + os)?, h)
}
