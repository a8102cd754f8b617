//! Every size of π0 and π0.5 as a config field. Presets: `pi0` and `pi05` (the real 3.3B models), `mid` (1/8 of
//! π0's widths at the same depths, for benchmarks), `tiny` and `tiny-pi05` (the same architectures at a few
//! hundred thousand parameters, for tests).
//!
//! Sizes come from a robofft architecture file, or from a checkpoint's `config.json` in openpi's
//! (`pi05`, `paligemma_variant`, `action_expert_variant`, `action_dim`, `action_horizon`, `max_token_len`,
//! `discrete_state_input`) or lerobot's (`type: "pi0" | "pi05"`, `chunk_size`, `max_action_dim`,
//! `max_state_dim`, `tokenizer_max_length`) form.

use crate::error::{Error, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// SigLIP vision tower (pre-LN ViT, no pooling head) + the linear multimodal projector.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VisionConfig {
    pub image_size: usize,
    pub patch_size: usize,
    pub width: usize,
    pub depth: usize,
    pub num_heads: usize,
    pub mlp_dim: usize,
    #[serde(default = "default_ln_eps")]
    pub layer_norm_eps: f64,
}

/// One Gemma decoder stack. Both experts must share `num_heads`, `num_kv_heads` and `head_dim`, because
/// their Q/K/V are concatenated along the token axis into one attention per layer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GemmaConfig {
    pub width: usize,
    pub depth: usize,
    pub mlp_dim: usize,
    pub num_heads: usize,
    pub num_kv_heads: usize,
    pub head_dim: usize,
    #[serde(default = "default_rms_eps")]
    pub rms_norm_eps: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Pi0Config {
    pub vision: VisionConfig,
    /// Expert 0: the PaliGemma language model that reads images and prompt.
    pub paligemma: GemmaConfig,
    /// Expert 1: the flow-matching action expert that reads state and noisy actions.
    pub action_expert: GemmaConfig,
    pub vocab_size: usize,
    /// Padded action width of the model (π0: 32); environments use a prefix of it.
    pub action_dim: usize,
    /// Padded state width (π0: 32, the same as `action_dim`).
    pub state_dim: usize,
    pub action_horizon: usize,
    pub max_token_len: usize,
    pub num_cameras: usize,
    #[serde(default = "default_rope_theta")]
    pub rope_theta: f64,
    /// π0.5 (openpi `pi05`): no state token; flow time conditions the action expert through adaRMSNorm.
    #[serde(default)]
    pub pi05: bool,
    /// π0.5 only: the normalised state goes into the prompt as 256-bin integers (openpi
    /// `discrete_state_input`; its `pi05_libero` sets it false, and then the model sees no state at all).
    #[serde(default)]
    pub discrete_state_input: bool,
}

fn default_ln_eps() -> f64 {
    1e-6
}
fn default_rms_eps() -> f64 {
    1e-6
}
fn default_rope_theta() -> f64 {
    10_000.0
}

impl GemmaConfig {
    /// openpi `gemma.get_config("gemma_2b")`.
    pub fn gemma_2b() -> Self {
        Self { width: 2048, depth: 18, mlp_dim: 16_384, num_heads: 8, num_kv_heads: 1, head_dim: 256, rms_norm_eps: 1e-6 }
    }
    /// openpi `gemma.get_config("gemma_300m")`.
    pub fn gemma_300m() -> Self {
        Self { width: 1024, depth: 18, mlp_dim: 4096, num_heads: 8, num_kv_heads: 1, head_dim: 256, rms_norm_eps: 1e-6 }
    }
    /// openpi's `dummy` variant (used by its own tests).
    pub fn dummy() -> Self {
        Self { width: 64, depth: 4, mlp_dim: 128, num_heads: 8, num_kv_heads: 1, head_dim: 16, rms_norm_eps: 1e-6 }
    }
    pub fn from_variant(name: &str) -> Option<Self> {
        // LoRA variants keep the base sizes; the adapters are merged before export in openpi.
        match name {
            "gemma_2b" | "gemma_2b_lora" => Some(Self::gemma_2b()),
            "gemma_300m" | "gemma_300m_lora" => Some(Self::gemma_300m()),
            "dummy" => Some(Self::dummy()),
            _ => None,
        }
    }
}

impl VisionConfig {
    /// SigLIP So400m/14 at 224 px, as π0 uses it (`pool_type="none"`).
    pub fn so400m_14_224() -> Self {
        Self { image_size: 224, patch_size: 14, width: 1152, depth: 27, num_heads: 16, mlp_dim: 4304, layer_norm_eps: 1e-6 }
    }
    /// Patches per image. Saturates instead of wrapping (a validated config never gets there: `validate`
    /// refuses any size whose products overflow).
    pub fn num_patches(&self) -> usize {
        (self.image_size / self.patch_size.max(1)).saturating_pow(2)
    }
}

impl Pi0Config {
    /// The real π0 (openpi `Pi0Config()`): 3.24B parameters.
    pub fn pi0() -> Self {
        Self {
            vision: VisionConfig::so400m_14_224(),
            paligemma: GemmaConfig::gemma_2b(),
            action_expert: GemmaConfig::gemma_300m(),
            vocab_size: 257_152,
            action_dim: 32,
            state_dim: 32,
            action_horizon: 50,
            max_token_len: 48,
            num_cameras: 3,
            rope_theta: 10_000.0,
            pi05: false,
            discrete_state_input: false,
        }
    }

    /// The real π0.5 (openpi `Pi0Config(pi05=True)`): π0's backbones, a 200-token prompt with the discrete
    /// state in it. openpi's `pi05_libero` is this with `action_horizon` 10 and `discrete_state_input` off.
    pub fn pi05() -> Self {
        Self { max_token_len: 200, pi05: true, discrete_state_input: true, ..Self::pi0() }
    }

    /// About 1/8 of π0's widths at π0's depths and token counts: the benchmark's mid-size model.
    pub fn mid() -> Self {
        Self {
            vision: VisionConfig { image_size: 224, patch_size: 14, width: 144, depth: 27, num_heads: 2, mlp_dim: 538, layer_norm_eps: 1e-6 },
            paligemma: GemmaConfig { width: 256, depth: 18, mlp_dim: 2048, num_heads: 8, num_kv_heads: 1, head_dim: 32, rms_norm_eps: 1e-6 },
            action_expert: GemmaConfig { width: 128, depth: 18, mlp_dim: 512, num_heads: 8, num_kv_heads: 1, head_dim: 32, rms_norm_eps: 1e-6 },
            vocab_size: 32_768,
            action_dim: 32,
            state_dim: 32,
            action_horizon: 50,
            max_token_len: 48,
            num_cameras: 3,
            rope_theta: 10_000.0,
            pi05: false,
            discrete_state_input: false,
        }
    }

    /// Same architecture as π0 at a few hundred thousand parameters; drives every test.
    pub fn tiny() -> Self {
        Self {
            vision: VisionConfig { image_size: 56, patch_size: 14, width: 32, depth: 2, num_heads: 2, mlp_dim: 64, layer_norm_eps: 1e-6 },
            paligemma: GemmaConfig { width: 64, depth: 2, mlp_dim: 128, num_heads: 8, num_kv_heads: 1, head_dim: 16, rms_norm_eps: 1e-6 },
            action_expert: GemmaConfig { width: 32, depth: 2, mlp_dim: 64, num_heads: 8, num_kv_heads: 1, head_dim: 16, rms_norm_eps: 1e-6 },
            vocab_size: 1024,
            action_dim: 8,
            state_dim: 8,
            action_horizon: 5,
            max_token_len: 16,
            num_cameras: 3,
            rope_theta: 10_000.0,
            pi05: false,
            discrete_state_input: false,
        }
    }

    /// The tiny sizes with π0.5's architecture in openpi's default form: the discrete state in the prompt
    /// (hence the longer prompt: the state's bins take about twenty tiny-vocabulary tokens).
    pub fn tiny_pi05() -> Self {
        Self { pi05: true, discrete_state_input: true, max_token_len: 48, ..Self::tiny() }
    }

    pub fn preset(name: &str) -> Option<Self> {
        match name {
            "pi0" => Some(Self::pi0()),
            "pi05" => Some(Self::pi05()),
            "mid" => Some(Self::mid()),
            "tiny" => Some(Self::tiny()),
            "tiny-pi05" => Some(Self::tiny_pi05()),
            _ => None,
        }
    }

    pub const PRESETS: &'static [&'static str] = &["pi0", "pi05", "mid", "tiny", "tiny-pi05"];

    /// "π0" or "π0.5".
    pub fn variant_name(&self) -> &'static str {
        if self.pi05 {
            "π0.5"
        } else {
            "π0"
        }
    }

    pub fn tokens_per_image(&self) -> usize {
        self.vision.num_patches()
    }
    pub fn prefix_len(&self) -> usize {
        self.num_cameras.saturating_mul(self.tokens_per_image()).saturating_add(self.max_token_len)
    }
    /// π0: one state token followed by the action tokens; π0.5: the action tokens alone.
    pub fn suffix_len(&self) -> usize {
        usize::from(!self.pi05).saturating_add(self.action_horizon)
    }

    /// The number of parameters, in closed form and in f64 (so that it cannot overflow): what `validate`
    /// bounds before any shape is multiplied in `usize`. Matches `weights::expected_tensors` to within the
    /// norms' and biases' few widths (the unit test pins it within 1 %).
    pub fn approx_parameter_count(&self) -> f64 {
        let v = &self.vision;
        let f = |x: usize| x as f64;
        let (vw, vm) = (f(v.width), f(v.mlp_dim));
        let vision_layer = 4.0 * vw * vw + 2.0 * vw * vm + vm + 9.0 * vw;
        let vision = 3.0 * f(v.patch_size) * f(v.patch_size) * vw + vw + f(v.num_patches()) * vw + f(v.depth) * vision_layer + 2.0 * vw;
        let gemma = |g: &GemmaConfig, ada: bool| {
            let (w, hd) = (f(g.width), f(g.head_dim));
            let attn = 2.0 * f(g.num_heads) * hd * w + 2.0 * f(g.num_kv_heads) * hd * w;
            // π0.5's adaRMSNorm: each norm is a width → 3·width dense layer instead of a scale.
            let norm = if ada { 3.0 * w * w + 3.0 * w } else { w };
            f(g.depth) * (attn + 3.0 * w * f(g.mlp_dim) + 2.0 * norm) + norm
        };
        let (d0, d1) = (f(self.paligemma.width), f(self.action_expert.width));
        let projections = vw * d0 + d0 + 2.0 * f(self.action_dim) * d1 + f(self.state_dim) * d1 + 3.0 * d1 * d1 + 6.0 * d1;
        vision + f(self.vocab_size) * d0 + gemma(&self.paligemma, false) + gemma(&self.action_expert, self.pi05) + projections
    }

    /// A generous estimate of the activation memory one observation needs during inference (bytes, f32):
    /// the largest live set of one prefix layer (hidden states, Q/K/V, the score matrix, the GeGLU MLP), the
    /// prefix KV cache of every layer, and one SigLIP layer per camera, doubled for the allocator's slack.
    /// Used to refuse batches that cannot fit before any work starts.
    pub fn inference_bytes_per_observation(&self) -> f64 {
        let (g, v) = (&self.paligemma, &self.vision);
        let t = self.prefix_len() as f64;
        let layer = t * (3.0 * g.width as f64 + 2.0 * g.mlp_dim as f64) + g.num_heads as f64 * t * t;
        let cache = (g.depth * 2 * g.num_kv_heads * g.head_dim) as f64 * t;
        let p = v.num_patches() as f64;
        let vision = self.num_cameras as f64 * (p * (3.0 * v.width as f64 + v.mlp_dim as f64) + v.num_heads as f64 * p * p);
        2.0 * 4.0 * (layer + cache + vision)
    }

    /// Checks the constraints the architecture relies on; the message names the offending field.
    pub fn validate(&self) -> std::result::Result<(), String> {
        let v = &self.vision;
        let (p, e) = (&self.paligemma, &self.action_expert);
        let mut bad = Vec::new();
        let positive = [
            ("vision.image_size", v.image_size),
            ("vision.patch_size", v.patch_size),
            ("vision.width", v.width),
            ("vision.num_heads", v.num_heads),
            ("vision.mlp_dim", v.mlp_dim),
            ("paligemma.width", p.width),
            ("paligemma.depth", p.depth),
            ("paligemma.mlp_dim", p.mlp_dim),
            ("paligemma.num_heads", p.num_heads),
            ("paligemma.num_kv_heads", p.num_kv_heads),
            ("paligemma.head_dim", p.head_dim),
            ("action_expert.width", e.width),
            ("action_expert.mlp_dim", e.mlp_dim),
            ("vocab_size", self.vocab_size),
            ("action_dim", self.action_dim),
            ("state_dim", self.state_dim),
            ("action_horizon", self.action_horizon),
            ("max_token_len", self.max_token_len),
            ("num_cameras", self.num_cameras),
        ];
        for (name, val) in positive {
            if val == 0 {
                bad.push(format!("{name} must be > 0"));
            }
        }
        if v.patch_size > 0 && !v.image_size.is_multiple_of(v.patch_size) {
            bad.push(format!("vision.image_size {} is not a multiple of vision.patch_size {}", v.image_size, v.patch_size));
        }
        if v.num_heads > 0 && !v.width.is_multiple_of(v.num_heads) {
            bad.push(format!("vision.width {} is not divisible by vision.num_heads {}", v.width, v.num_heads));
        }
        if p.depth != e.depth {
            bad.push(format!("paligemma.depth {} != action_expert.depth {}: the experts share one attention per layer", p.depth, e.depth));
        }
        for (field, a, b) in [("num_heads", p.num_heads, e.num_heads), ("num_kv_heads", p.num_kv_heads, e.num_kv_heads), ("head_dim", p.head_dim, e.head_dim)] {
            if a != b {
                bad.push(format!("paligemma.{field} {a} != action_expert.{field} {b}: the experts share one attention"));
            }
        }
        if p.num_kv_heads > 0 && p.num_heads % p.num_kv_heads != 0 {
            bad.push(format!("num_heads {} is not a multiple of num_kv_heads {}", p.num_heads, p.num_kv_heads));
        }
        if p.head_dim % 2 != 0 {
            bad.push(format!("head_dim {} must be even for rotate-half RoPE", p.head_dim));
        }
        if e.width % 2 != 0 {
            bad.push(format!("action_expert.width {} must be even for the sin/cos time embedding", e.width));
        }
        if self.discrete_state_input && !self.pi05 {
            bad.push("discrete_state_input needs pi05: π0 reads the state through its state token".into());
        }
        // Every float of the architecture: a negative or zero ε (or θ) does not fail anywhere, it turns every
        // output into NaN.
        for (name, val) in [
            ("vision.layer_norm_eps", v.layer_norm_eps),
            ("paligemma.rms_norm_eps", p.rms_norm_eps),
            ("action_expert.rms_norm_eps", e.rms_norm_eps),
            ("rope_theta", self.rope_theta),
        ] {
            if !(val > 0.0 && val.is_finite()) {
                bad.push(format!("{name} = {val} is out of range (> 0, finite)"));
            }
        }
        bad.extend(self.size_problems());
        if bad.is_empty() {
            Ok(())
        } else {
            Err(bad.join("; "))
        }
    }

    /// Bounds that keep every shape product of the model inside `usize` (and its loops finite) whatever a
    /// file says: depths, token counts and the parameter count. They are far above anything that runs (the
    /// real π0 has 27 + 18 layers, 816 prefix tokens and 3.3e9 parameters); whether a size fits the machine
    /// is the memory estimates' question (`init`, `sample`, the RL trainer), not this one.
    fn size_problems(&self) -> Vec<String> {
        let v = &self.vision;
        let mut bad = Vec::new();
        for (name, depth) in [("vision.depth", v.depth), ("paligemma.depth", self.paligemma.depth), ("action_expert.depth", self.action_expert.depth)] {
            if depth > MAX_DEPTH {
                bad.push(format!("{name} = {depth} is out of range (at most {MAX_DEPTH} layers)"));
            }
        }
        let side = v.image_size / v.patch_size.max(1);
        let patches = side.checked_mul(side);
        let prefix = patches.and_then(|n| n.checked_mul(self.num_cameras)).and_then(|n| n.checked_add(self.max_token_len));
        match (patches, prefix) {
            (Some(n), _) if n > MAX_TOKENS => bad.push(format!(
                "vision.image_size = {} with vision.patch_size = {} gives {n} tokens per image, more than {MAX_TOKENS} (largest image_size: {})",
                v.image_size,
                v.patch_size,
                (MAX_TOKENS as f64).sqrt().floor() as usize * v.patch_size.max(1)
            )),
            (None, _) => bad.push(format!(
                "vision.image_size = {} with vision.patch_size = {} gives ({side})² tokens per image, which overflows (at most {MAX_TOKENS}; largest image_size: {})",
                v.image_size,
                v.patch_size,
                (MAX_TOKENS as f64).sqrt().floor() as usize * v.patch_size.max(1)
            )),
            (Some(_), p) if p.is_none_or(|p| p > MAX_TOKENS) => bad.push(format!(
                "the prefix (num_cameras {} × tokens per image + max_token_len {}) is longer than {MAX_TOKENS} tokens",
                self.num_cameras, self.max_token_len
            )),
            _ => {}
        }
        if self.action_horizon > MAX_TOKENS {
            bad.push(format!("action_horizon = {} is out of range (at most {MAX_TOKENS})", self.action_horizon));
        }
        if bad.is_empty() {
            let n = self.approx_parameter_count();
            if n.is_nan() || n > MAX_PARAMETERS {
                bad.push(format!(
                    "the architecture has about {n:.3e} parameters, more than {MAX_PARAMETERS:.3e} (no machine holds that; the real π0 has 3.3e9)"
                ));
            }
        }
        bad
    }

    /// The size-like fields that `largest_fitting` searches when a config does not fit the machine, with a
    /// getter and a setter each (`paligemma.depth` sets both experts' depths, which must be equal).
    pub const SIZE_KEYS: &'static [&'static str] = &[
        "vocab_size",
        "vision.image_size",
        "vision.width",
        "vision.depth",
        "vision.mlp_dim",
        "paligemma.width",
        "paligemma.depth",
        "paligemma.mlp_dim",
        "action_expert.width",
        "action_expert.mlp_dim",
        "num_cameras",
        "max_token_len",
        "action_horizon",
    ];

    pub fn size_field(&self, key: &str) -> usize {
        match key {
            "vocab_size" => self.vocab_size,
            "vision.image_size" => self.vision.image_size,
            "vision.width" => self.vision.width,
            "vision.depth" => self.vision.depth,
            "vision.mlp_dim" => self.vision.mlp_dim,
            "paligemma.width" => self.paligemma.width,
            "paligemma.depth" => self.paligemma.depth,
            "paligemma.mlp_dim" => self.paligemma.mlp_dim,
            "action_expert.width" => self.action_expert.width,
            "action_expert.mlp_dim" => self.action_expert.mlp_dim,
            "num_cameras" => self.num_cameras,
            "max_token_len" => self.max_token_len,
            "action_horizon" => self.action_horizon,
            _ => 0,
        }
    }

    pub fn with_size_field(&self, key: &str, value: usize) -> Self {
        let mut c = self.clone();
        match key {
            "vocab_size" => c.vocab_size = value,
            "vision.image_size" => c.vision.image_size = value,
            "vision.width" => c.vision.width = value,
            "vision.depth" => c.vision.depth = value,
            "vision.mlp_dim" => c.vision.mlp_dim = value,
            "paligemma.width" => c.paligemma.width = value,
            "paligemma.depth" => (c.paligemma.depth, c.action_expert.depth) = (value, value),
            "paligemma.mlp_dim" => c.paligemma.mlp_dim = value,
            "action_expert.width" => c.action_expert.width = value,
            "action_expert.mlp_dim" => c.action_expert.mlp_dim = value,
            "num_cameras" => c.num_cameras = value,
            "max_token_len" => c.max_token_len = value,
            "action_horizon" => c.action_horizon = value,
            _ => {}
        }
        c
    }

    /// Which one size field to name when `bytes(cfg)` exceeds `avail` bytes: the one furthest above the largest
    /// value that fits with the others held fixed. Returns (key, value, largest value that fits).
    pub fn oversized_field(&self, avail: f64, bytes: impl Fn(&Self) -> f64) -> Option<(&'static str, usize, usize)> {
        let mut best: Option<(&'static str, usize, usize, f64)> = None;
        for &key in Self::SIZE_KEYS {
            let value = self.size_field(key);
            if let Some(fit) = largest_fitting(value, |x| bytes(&self.with_size_field(key, x)) <= avail) {
                let ratio = value as f64 / fit as f64;
                if best.is_none_or(|b| ratio > b.3) {
                    best = Some((key, value, fit, ratio));
                }
            }
        }
        best.map(|(k, v, f, _)| (k, v, f))
    }

    /// Reads a robofft architecture file (JSON with exactly the fields of this struct).
    pub fn from_arch_file(path: &Path) -> Result<Self> {
        let text = crate::fsio::read_text(path, crate::fsio::MAX_TEXT_BYTES)?;
        let cfg: Self = serde_json::from_str(&text).map_err(|e| Error::Config { path: path.into(), msg: e.to_string() })?;
        cfg.validate().map_err(|msg| Error::Config { path: path.into(), msg })?;
        Ok(cfg)
    }

    /// Sizes of a checkpoint: its `robofft_architecture.json` when present (robofft's non-standard sizes),
    /// else its `config.json` (robofft's older files with the architecture inside, openpi's or lerobot's).
    pub fn from_checkpoint_config(path: &Path) -> Result<Self> {
        // config.json is read (and must be valid) even when robofft_architecture.json gives the sizes: a broken
        // or foreign config beside the weights is an error, not something to skip silently.
        let text = crate::fsio::read_text(path, crate::fsio::MAX_TEXT_BYTES)?;
        let value: serde_json::Value = serde_json::from_str(&text).map_err(|e| Error::Config { path: path.into(), msg: format!("not JSON: {e}") })?;
        let from_config = Self::from_checkpoint_json(&value).map_err(|msg| Error::Config { path: path.into(), msg });
        let arch = path.with_file_name(ARCH_FILE);
        if arch.is_file() {
            // The architecture file overrides the sizes; what config.json says about the policy type still holds.
            if let Err(Error::Config { msg, .. }) = &from_config {
                if msg.contains("not supported") || msg.contains("not a JSON object") {
                    return from_config;
                }
            }
            return Self::from_arch_file(&arch);
        }
        from_config
    }

    pub fn from_checkpoint_json(value: &serde_json::Value) -> std::result::Result<Self, String> {
        let obj = value.as_object().ok_or("config.json is not a JSON object")?;
        if let Some(arch) = obj.get(ARCH_KEY) {
            let cfg: Self = serde_json::from_value(arch.clone()).map_err(|e| format!("`{ARCH_KEY}`: {e}"))?;
            cfg.validate()?;
            return Ok(cfg);
        }
        // lerobot names the policy with `type`; openpi's config has a `pi05` flag.
        let lerobot_pi05 = match obj.get("type").map(|t| t.as_str()) {
            None => None,
            Some(Some("pi0")) => Some(false),
            Some(Some("pi05")) => Some(true),
            Some(t) => {
                return Err(format!(
                    "policy type {} is not supported: robofft implements π0 and π0.5 (`type`: \"pi0\" or \"pi05\")",
                    t.map_or("(not a string)".to_string(), |t| format!("`{t}`"))
                ))
            }
        };
        let openpi_pi05 = match obj.get("pi05") {
            None => None,
            Some(v) => Some(v.as_bool().ok_or_else(|| format!("`pi05` must be true or false, found {v}"))?),
        };
        if let (Some(a), Some(b)) = (lerobot_pi05, openpi_pi05) {
            if a != b {
                return Err(format!("`type` says {} but `pi05` is {b}", if a { "pi05" } else { "pi0" }));
            }
        }
        let pi05 = lerobot_pi05.or(openpi_pi05).unwrap_or(false);
        let discrete_state_input = match obj.get("discrete_state_input") {
            // openpi's default is `pi05`; lerobot's PI05 always writes the state into the prompt.
            None => pi05,
            Some(v) => v.as_bool().ok_or_else(|| format!("`discrete_state_input` must be true or false, found {v}"))?,
        };
        let variant = |key: &str, default: &str| -> std::result::Result<GemmaConfig, String> {
            let name = obj.get(key).and_then(|v| v.as_str()).unwrap_or(default);
            GemmaConfig::from_variant(name).ok_or_else(|| format!("`{key}` = `{name}` is not a known variant (gemma_2b, gemma_300m, their _lora forms, dummy)"))
        };
        let usize_of = |keys: &[&str], default: usize| -> std::result::Result<usize, String> {
            for k in keys {
                if let Some(v) = obj.get(*k) {
                    return v.as_u64().map(|x| x as usize).ok_or_else(|| format!("`{k}` must be a positive integer, found {v}"));
                }
            }
            Ok(default)
        };
        let base = if pi05 { Self::pi05() } else { Self::pi0() };
        let action_dim = usize_of(&["action_dim", "max_action_dim"], base.action_dim)?;
        let cfg = Self {
            paligemma: variant("paligemma_variant", "gemma_2b")?,
            action_expert: variant("action_expert_variant", "gemma_300m")?,
            action_dim,
            state_dim: usize_of(&["max_state_dim"], action_dim)?,
            action_horizon: usize_of(&["action_horizon", "chunk_size"], base.action_horizon)?,
            max_token_len: usize_of(&["max_token_len", "tokenizer_max_length"], base.max_token_len)?,
            discrete_state_input,
            ..base
        };
        cfg.validate()?;
        Ok(cfg)
    }

    /// The checkpoint `config.json` robofft writes: a lerobot `PI0Config` / `PI05Config` (draccus rejects
    /// unknown keys, so nothing else goes in), with π0's camera names and the features lerobot needs to build
    /// its processors.
    pub fn to_checkpoint_json(&self, n_action_steps: usize) -> serde_json::Value {
        let s = self.vision.image_size;
        let mut input = serde_json::Map::new();
        for cam in CAMERA_NAMES.iter().take(self.num_cameras) {
            input.insert(format!("observation.images.{cam}"), serde_json::json!({"type": "VISUAL", "shape": [3, s, s]}));
        }
        input.insert("observation.state".into(), serde_json::json!({"type": "STATE", "shape": [self.state_dim]}));
        serde_json::json!({
            "type": if self.pi05 { "pi05" } else { "pi0" },
            "n_obs_steps": 1,
            "input_features": input,
            "output_features": {"action": {"type": "ACTION", "shape": [self.action_dim]}},
            "paligemma_variant": "gemma_2b",
            "action_expert_variant": "gemma_300m",
            "chunk_size": self.action_horizon,
            "n_action_steps": n_action_steps,
            "max_state_dim": self.state_dim,
            "max_action_dim": self.action_dim,
            "tokenizer_max_length": self.max_token_len,
            "num_inference_steps": 10,
            "image_resolution": [s, s],
        })
    }

    /// The full architecture for `robofft_architecture.json`, when it is not the real π0's or π0.5's (which
    /// lerobot and openpi build from the variant names in `config.json`), or when `config.json` cannot say it
    /// (lerobot's `PI05Config` always puts the discrete state in the prompt: a π0.5 without it needs the file).
    pub fn architecture_json(&self) -> Option<serde_json::Value> {
        let standard = Self {
            action_horizon: self.action_horizon,
            max_token_len: self.max_token_len,
            action_dim: self.action_dim,
            state_dim: self.state_dim,
            ..if self.pi05 { Self::pi05() } else { Self::pi0() }
        };
        (*self != standard).then(|| serde_json::to_value(self).expect("config serialises"))
    }
}

/// The most layers a stack may have (`validate`): π0 has 27 (SigLIP) and 18 (Gemma).
pub const MAX_DEPTH: usize = 1024;
/// The most tokens per image, in the prefix, or in the action chunk (`validate`): π0.5's prefix is 968.
pub const MAX_TOKENS: usize = 1 << 20;
/// The most parameters an architecture may have (`validate`): 2⁵⁰ (4.5 PB in f32), so that every tensor's
/// element and byte count fits `usize` with room to spare; the real π0 has 3.3e9. Whether it fits the machine
/// is `init`'s and the trainer's memory check.
pub const MAX_PARAMETERS: f64 = 1_125_899_906_842_624.0;

/// The largest `x` in 1..`current` for which `fits(x)` holds, `fits` being monotone (true up to some value);
/// `None` when not even 1 fits. About 64 evaluations at most.
pub fn largest_fitting(current: usize, fits: impl Fn(usize) -> bool) -> Option<usize> {
    if current <= 1 || !fits(1) {
        return None;
    }
    let (mut lo, mut hi) = (1usize, current); // fits(lo), and `current` is taken not to fit
    while hi - lo > 1 {
        let mid = lo + (hi - lo) / 2;
        if fits(mid) {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    Some(lo)
}

/// The memory this process may plan to use, in GiB: the kernel's `MemAvailable`, capped by
/// `ROBOFFT_MEMORY_GIB` (a shared machine, a container limit). `None` when neither is known.
pub fn available_memory_gib() -> Option<f64> {
    // The kernel's own file: neither a FIFO nor unbounded.
    #[allow(clippy::disallowed_methods)]
    let avail = std::fs::read_to_string("/proc/meminfo").ok().and_then(|text| {
        let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
        let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
        Some(kb / (1024.0 * 1024.0))
    });
    match (avail, memory_cap_gib()) {
        (Some(a), Some(c)) => Some(a.min(c)),
        (a, c) => a.or(c),
    }
}

/// `ROBOFFT_MEMORY_GIB`: a cap on the memory robofft counts as free (a share of a machine, or a test's limit).
/// Read where memory is estimated; [`check_memory_cap_env`] has refused a value that does not parse before.
fn memory_cap_gib() -> Option<f64> {
    std::env::var("ROBOFFT_MEMORY_GIB").ok().and_then(|v| v.trim().parse::<f64>().ok()).filter(|c| c.is_finite() && *c > 0.0)
}

/// Refuses a `ROBOFFT_MEMORY_GIB` that is set but is not a positive, finite number of GiB (`4G`, `-1`, `nan`):
/// ignoring it would run uncapped a job its user meant to limit. Called once when robofft starts.
pub fn check_memory_cap_env() -> Result<()> {
    // Set but empty (`ROBOFFT_MEMORY_GIB= robofft …`) reads as unset, as the shell idiom means.
    let Some(v) = std::env::var_os("ROBOFFT_MEMORY_GIB").filter(|v| !v.is_empty()) else { return Ok(()) };
    let ok = v.to_str().and_then(|s| s.trim().parse::<f64>().ok()).filter(|c| c.is_finite() && *c > 0.0);
    if ok.is_none() {
        return Err(Error::Input(format!(
            "ROBOFFT_MEMORY_GIB = {:?} is not a memory size: give a positive number of GiB, e.g. ROBOFFT_MEMORY_GIB=4 or 0.5 (no unit), or unset it",
            v.to_string_lossy()
        )));
    }
    Ok(())
}

/// Memory free for tensors on `device`, in GiB: the CUDA driver's free device memory on a GPU, the
/// machine's `MemAvailable` on the CPU; both capped by `ROBOFFT_MEMORY_GIB`. `None` when it cannot be read.
pub fn free_memory_gib(device: &candle_core::Device) -> Option<f64> {
    match device {
        #[cfg(feature = "cuda")]
        candle_core::Device::Cuda(dev) => {
            let (free, _total) = dev.cuda_stream().context().mem_get_info().ok()?;
            let free = free as f64 / f64::from(1u32 << 30);
            Some(memory_cap_gib().map_or(free, |c| free.min(c)))
        }
        _ => available_memory_gib(),
    }
}

/// Bytes as GiB with one decimal, as MiB below 1 GiB.
pub fn gib(bytes: f64) -> String {
    let g = bytes / f64::from(1u32 << 30);
    if g < 1.0 {
        format!("{:.1} MiB", bytes / f64::from(1u32 << 20))
    } else {
        format!("{g:.1} GiB")
    }
}

/// π0's camera slots (openpi `IMAGE_KEYS`); LIBERO fills the first two.
pub const CAMERA_NAMES: [&str; 3] = ["base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"];

/// File beside `config.json` that holds a non-standard architecture (the tiny and mid sizes).
pub const ARCH_FILE: &str = "robofft_architecture.json";

/// Key under which older robofft checkpoints stored a non-standard architecture inside `config.json`.
pub const ARCH_KEY: &str = "robofft_architecture";

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_closed_form_parameter_count_matches_the_tensors() {
        for name in Pi0Config::PRESETS {
            let cfg = Pi0Config::preset(name).unwrap();
            let exact: f64 = crate::weights::expected_tensors(&cfg).unwrap().values().map(|s| s.iter().product::<usize>() as f64).sum();
            let approx = cfg.approx_parameter_count();
            assert!((approx / exact - 1.0).abs() < 0.01, "{name}: {approx} vs {exact}");
        }
    }

    #[test]
    fn sizes_that_overflow_are_refused_and_the_search_finds_the_boundary() {
        let mut cfg = Pi0Config::tiny();
        (cfg.vision.image_size, cfg.vision.patch_size) = (1 << 33, 1);
        assert!(cfg.validate().unwrap_err().contains("overflows"));
        assert_eq!(cfg.vision.num_patches(), usize::MAX);
        assert_eq!(largest_fitting(1000, |x| x <= 417), Some(417));
        assert_eq!(largest_fitting(1000, |_| false), None);
    }
}
