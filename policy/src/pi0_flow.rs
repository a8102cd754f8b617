//! π0 / π0.5 behind the model interface: the conditioning is the prefix KV cache (images, prompt; π0's
//! state token rides in the suffix), the velocity and its action-token features come from the action expert.

use crate::flow_policy::{Conditioning, FlowPolicy, Velocity};
use anyhow::Result;
use candle_core::{DType, Device, Tensor};
use rand::RngCore;
use robofft_model::attention::LayerCache;
use robofft_model::flow::{flow_matching_loss, gaussian, sample_pi0_time, sample_with_cache, Sampler};
use robofft_model::{Observation, Params, Pi0, PrefixCache};

impl From<PrefixCache> for Conditioning {
    fn from(cache: PrefixCache) -> Self {
        let batch = cache.batch();
        Conditioning::new(cache, batch)
    }
}

impl FlowPolicy for Pi0 {
    fn device(&self) -> &Device {
        Pi0::device(self)
    }
    fn action_horizon(&self) -> usize {
        self.cfg.action_horizon
    }
    fn action_dim(&self) -> usize {
        self.cfg.action_dim
    }
    fn feature_width(&self) -> usize {
        self.cfg.action_expert.width
    }
    fn cameras(&self) -> (usize, usize) {
        (self.cfg.num_cameras, self.cfg.vision.image_size)
    }
    fn condition(&self, obs: &Observation) -> Result<Conditioning> {
        Ok(self.prefix_cache(obs)?.into())
    }
    fn detach(&self, c: &Conditioning) -> Result<Conditioning> {
        Ok(c.get::<PrefixCache>()?.detach().into())
    }
    fn velocity(&self, c: &Conditioning, state: &Tensor, x_t: &Tensor, t: &[f32]) -> Result<Velocity> {
        let out = Pi0::velocity(self, c.get::<PrefixCache>()?, state, x_t, t)?;
        Ok(Velocity { velocity: out.velocity, action_hidden: out.action_hidden })
    }
    fn flow_matching_error(&self, c: &Conditioning, state: &Tensor, actions: &Tensor, t: &[f32], noise: &Tensor) -> Result<Tensor> {
        Ok(flow_matching_loss(self, c.get::<PrefixCache>()?, state, actions, t, noise, None)?.per_element)
    }
    fn sample(&self, c: &Conditioning, state: &Tensor, noise: &Tensor, sampler: Sampler, mut rng: &mut dyn RngCore) -> Result<Tensor> {
        Ok(sample_with_cache(self, c.get::<PrefixCache>()?, state, noise, sampler, &mut rng)?.actions)
    }
    fn behaviour_cloning_loss(&self, obs: &Observation, actions: &Tensor, weights: &Tensor, mut rng: &mut dyn RngCore) -> Result<Tensor> {
        let (b, h, a) = actions.dims3()?;
        let cache = self.prefix_cache(obs)?;
        let t = sample_pi0_time(&mut rng, b);
        let noise = gaussian(&mut rng, &[b, h, a], self.device())?;
        let fm = flow_matching_loss(self, &cache, &obs.state, actions, &t, &noise, None)?;
        Ok(fm.per_element.broadcast_mul(weights)?.flatten_from(1)?.sum(1)?.mean_all()?)
    }
    /// The prefix KV cache per observation: each layer's K and V narrowed to the row (views of the batch's
    /// tensors, converted to `dtype` first when it is not theirs) and its pad mask.
    fn conditioning_rows(&self, c: &Conditioning, dtype: DType) -> Result<Option<Vec<Conditioning>>> {
        let cache = c.get::<PrefixCache>()?;
        let conv = |t: &Tensor| -> Result<Tensor> { Ok(if t.dtype() == dtype { t.detach() } else { t.detach().to_dtype(dtype)? }) };
        let layers: Vec<(Tensor, Tensor)> = cache.layers.iter().map(|l| Ok((conv(&l.k)?, conv(&l.v)?))).collect::<Result<_>>()?;
        let mut rows = Vec::with_capacity(cache.batch());
        for (i, pad) in cache.pad.iter().enumerate() {
            let layers = layers.iter().map(|(k, v)| Ok(LayerCache { k: k.narrow(0, i, 1)?, v: v.narrow(0, i, 1)? })).collect::<Result<Vec<_>>>()?;
            rows.push(PrefixCache { layers, pad: vec![pad.clone()] }.into());
        }
        Ok(Some(rows))
    }
    fn stack_conditioning(&self, rows: &[&Conditioning]) -> Result<Conditioning> {
        let caches: Vec<&PrefixCache> = rows.iter().map(|r| r.get::<PrefixCache>()).collect::<Result<_>>()?;
        let first = caches.first().ok_or_else(|| anyhow::anyhow!("no prefix rows to stack"))?;
        let cat = |f: &dyn Fn(&LayerCache) -> &Tensor, l: usize| -> Result<Tensor> {
            let parts: Vec<&Tensor> = caches.iter().map(|c| f(&c.layers[l])).collect();
            Ok(Tensor::cat(&parts, 0)?.to_dtype(DType::F32)?)
        };
        let layers = (0..first.layers.len()).map(|l| Ok(LayerCache { k: cat(&|c| &c.k, l)?, v: cat(&|c| &c.v, l)? })).collect::<Result<Vec<_>>>()?;
        Ok(PrefixCache { layers, pad: caches.iter().flat_map(|c| c.pad.iter().cloned()).collect() }.into())
    }
    /// K and V of every prefix layer for one observation: 2 × depth × KV heads × prefix tokens × head dim.
    fn conditioning_row_bytes(&self, dtype: DType) -> usize {
        let g = &self.cfg.paligemma;
        2 * g.depth * g.num_kv_heads * self.cfg.prefix_len() * g.head_dim * dtype.size_in_bytes()
    }
    fn with_params(&self, params: &Params) -> Result<Box<dyn FlowPolicy>> {
        Ok(Box::new(Pi0::new(&self.cfg, params, self.device())?))
    }
}
