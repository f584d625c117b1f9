//! A small convolutional encoder with spatial soft-argmax keypoints, the
//! benchmark tier's alternative to the ViT.
//!
//! Three stride-2/1 convolutions turn each camera image into `keypoints`
//! feature maps; a spatial softmax over each map gives the expected image
//! position of its activation — a keypoint (Levine et al., "End-to-end
//! training of deep visuomotor policies"). Each keypoint becomes one token
//! (its coordinates and a learned identity embedding), and the flattened
//! keypoints of all cameras are the encoder features for the detectors.
//!
//! Why it exists: trained from scratch on a few thousand frames, the ViT did
//! not learn to localise the benchmark's few-pixel objects within the CPU
//! budget (open-loop error no better than the mean), while keypoints are a
//! strong inductive bias for exactly that.

use candle_core::{D, Module, Result, Tensor};
use candle_nn::{Conv2d, Conv2dConfig, Init, VarBuilder};
use serde::{Deserialize, Serialize};

use crate::nn::Linear;

/// Sizes of the keypoint encoder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct CnnConfig {
    /// Input side, pixels.
    pub image_size: usize,
    /// Channels of the first two convolutions.
    pub channels: [usize; 2],
    /// Keypoints per camera (channels of the last convolution).
    pub keypoints: usize,
    /// Width of a keypoint token.
    pub token_width: usize,
    /// Softmax temperature of the spatial soft-argmax.
    pub temperature: f64,
}

impl Default for CnnConfig {
    fn default() -> Self {
        Self {
            image_size: 64,
            channels: [16, 32],
            keypoints: 16,
            token_width: 64,
            temperature: 1.0,
        }
    }
}

/// The encoder.
pub struct KeypointCnn {
    cfg: CnnConfig,
    conv1: Conv2d,
    conv2: Conv2d,
    conv3: Conv2d,
    coords: Tensor,
    token_proj: Linear,
    identity: Tensor,
}

fn conv(vb: &VarBuilder, cin: usize, cout: usize, k: usize, stride: usize) -> Result<Conv2d> {
    let fan_in = (cin * k * k) as f64;
    let bound = 1.0 / fan_in.sqrt();
    let w = vb.get_with_hints(
        (cout, cin, k, k),
        "weight",
        Init::Uniform {
            lo: -bound,
            up: bound,
        },
    )?;
    let b = vb.get_with_hints(
        cout,
        "bias",
        Init::Uniform {
            lo: -bound,
            up: bound,
        },
    )?;
    Ok(Conv2d::new(
        w,
        Some(b),
        Conv2dConfig {
            padding: k / 2,
            stride,
            ..Conv2dConfig::default()
        },
    ))
}

impl KeypointCnn {
    /// An encoder under `vb`.
    pub fn new(vb: &VarBuilder, cfg: &CnnConfig) -> Result<Self> {
        if cfg.image_size < 8 || !cfg.image_size.is_multiple_of(4) || cfg.keypoints == 0 {
            candle_core::bail!(
                "keypoint encoder: image_size must be a multiple of 4 (≥ 8) and keypoints ≥ 1"
            );
        }
        let [c1, c2] = cfg.channels;
        let conv1 = conv(&vb.pp("conv1"), 3, c1, 5, 2)?;
        let conv2 = conv(&vb.pp("conv2"), c1, c2, 3, 2)?;
        let conv3 = conv(&vb.pp("conv3"), c2, cfg.keypoints, 3, 1)?;
        let side = cfg.image_size / 4;
        // Pixel-centre coordinates in [-1, 1] of the final feature map, (h·w, 2).
        let mut xy = Vec::with_capacity(side * side * 2);
        for r in 0..side {
            for c in 0..side {
                xy.push((c as f32 + 0.5) / side as f32 * 2.0 - 1.0);
                xy.push(1.0 - (r as f32 + 0.5) / side as f32 * 2.0);
            }
        }
        let coords = Tensor::from_vec(xy, (side * side, 2), vb.device())?;
        let token_proj = Linear::new(&vb.pp("token_proj"), 2, cfg.token_width, true)?;
        let identity = vb.get_with_hints(
            (cfg.keypoints, cfg.token_width),
            "identity",
            Init::Randn {
                mean: 0.0,
                stdev: 0.02,
            },
        )?;
        Ok(Self {
            cfg: cfg.clone(),
            conv1,
            conv2,
            conv3,
            coords,
            token_proj,
            identity,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &CnnConfig {
        &self.cfg
    }

    /// Keypoints `(B, keypoints, 2)` of images `(B, 3, H, W)` in [-1, 1].
    pub fn keypoints(&self, images: &Tensor) -> Result<Tensor> {
        let (b, _, h, w) = images.dims4()?;
        if h != self.cfg.image_size || w != self.cfg.image_size {
            candle_core::bail!(
                "keypoint encoder expects {0}×{0} images, got {h}×{w}",
                self.cfg.image_size
            );
        }
        let x = self.conv1.forward(images)?.relu()?;
        let x = self.conv2.forward(&x)?.relu()?;
        let x = self.conv3.forward(&x)?;
        let (_, k, fh, fw) = x.dims4()?;
        let logits = (x.reshape((b, k, fh * fw))? / self.cfg.temperature)?;
        let p = if crate::fused::fusable(&logits) {
            crate::fused::softmax_last_dim(&logits)?
        } else {
            candle_nn::ops::softmax(&logits, D::Minus1)?
        };
        // Expected coordinates: (B, k, h·w) × (h·w, 2).
        p.reshape((b * k, fh * fw))?
            .matmul(&self.coords)?
            .reshape((b, k, 2))
    }

    /// Keypoint tokens `(B, keypoints, token_width)`.
    pub fn tokens(&self, images: &Tensor) -> Result<Tensor> {
        let kp = self.keypoints(images)?;
        let b = kp.dim(0)?;
        let t = self.token_proj.forward(&kp)?;
        let id = crate::nn::expand_rows(&self.identity, b)?.reshape(t.shape())?;
        t + id
    }
}
