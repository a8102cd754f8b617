//! A rollout sample's model inputs, pre-processed once. The rollout turns each environment observation into
//! the model's inputs (images resized and mapped to [−1, 1], state normalised and padded, prompt tokenised)
//! for its policy call; each sample keeps its row of them, and every epoch's micro-batches stack those rows
//! instead of pre-processing the observation again. Stacking the same values in the same order gives the
//! tensors the pre-processing would give, bit for bit.

use anyhow::{ensure, Result};
use candle_core::{Device, Tensor};
use robofft_model::Observation;

/// One observation's model inputs on the host (one row of an `Observation`).
#[derive(Debug, Clone, Default)]
pub struct ModelInput {
    /// [cameras, 3, S, S] flattened, f32 in [−1, 1].
    pub images: Vec<f32>,
    /// (cameras, 3, S, S).
    pub image_shape: [usize; 4],
    pub image_masks: Vec<bool>,
    /// [L] token ids, right-padded.
    pub tokens: Vec<u32>,
    pub token_masks: Vec<bool>,
    /// [state_dim], normalised and zero-padded.
    pub state: Vec<f32>,
}

impl ModelInput {
    /// A batch of model inputs → its rows, in one device → host copy per tensor.
    pub fn rows(o: &Observation) -> Result<Vec<Self>> {
        let b = o.batch();
        let (_, c, ch, h, w) = o.images.dims5()?;
        let images = o.images.flatten_all()?.to_vec1::<f32>()?;
        let tokens = o.tokens.flatten_all()?.to_vec1::<u32>()?;
        let state = o.state.flatten_all()?.to_vec1::<f32>()?;
        let (ni, nt, ns) = (images.len() / b.max(1), tokens.len() / b.max(1), state.len() / b.max(1));
        Ok((0..b)
            .map(|i| Self {
                images: images[i * ni..(i + 1) * ni].to_vec(),
                image_shape: [c, ch, h, w],
                image_masks: o.image_masks[i].clone(),
                tokens: tokens[i * nt..(i + 1) * nt].to_vec(),
                token_masks: o.token_masks[i].clone(),
                state: state[i * ns..(i + 1) * ns].to_vec(),
            })
            .collect())
    }

    /// Rows → the batch of model inputs on `device` (what pre-processing their observations together gives).
    pub fn stack(rows: &[&Self], device: &Device) -> Result<Observation> {
        ensure!(!rows.is_empty(), "stacking an empty batch of model inputs");
        let b = rows.len();
        let [c, ch, h, w] = rows[0].image_shape;
        ensure!(rows.iter().all(|r| r.image_shape == rows[0].image_shape), "model inputs of different image shapes in one batch");
        let cat = |f: &dyn Fn(&Self) -> &[f32]| {
            let mut out = Vec::with_capacity(b * f(rows[0]).len());
            for r in rows {
                out.extend_from_slice(f(r));
            }
            out
        };
        Ok(Observation {
            images: Tensor::from_vec(cat(&|r| &r.images), (b, c, ch, h, w), device)?,
            image_masks: rows.iter().map(|r| r.image_masks.clone()).collect(),
            tokens: Tensor::from_vec(rows.iter().flat_map(|r| r.tokens.iter().copied()).collect::<Vec<u32>>(), (b, rows[0].tokens.len()), device)?,
            token_masks: rows.iter().map(|r| r.token_masks.clone()).collect(),
            state: Tensor::from_vec(cat(&|r| &r.state), (b, rows[0].state.len()), device)?,
        })
    }
}
