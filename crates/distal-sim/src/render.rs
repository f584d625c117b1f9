//! Rendering with tiny-skia: a top-down scene camera and wrist cameras that
//! follow the effectors, with the visual perturbations (viewpoint, lighting,
//! table texture, sensor noise) applied here.

use rand::Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};
use tiny_skia::{Color, FillRule, Paint, PathBuilder, Pixmap, Rect, Stroke, Transform};

use crate::world::{HAND_RADIUS, ShapeDesc, TABLE_HALF, World};

/// An RGB8 image, row-major, `height × width × 3`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Image {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// `height · width · 3` bytes.
    pub rgb: Vec<u8>,
}

impl Image {
    /// The RGB value at `(x, y)`.
    pub fn pixel(&self, x: u32, y: u32) -> [u8; 3] {
        let i = ((y * self.width + x) * 3) as usize;
        [self.rgb[i], self.rgb[i + 1], self.rgb[i + 2]]
    }

    /// Encodes the image as PNG.
    pub fn to_png(&self) -> Vec<u8> {
        let mut rgba = Vec::with_capacity(self.rgb.len() / 3 * 4);
        for px in self.rgb.chunks_exact(3) {
            rgba.extend_from_slice(&[px[0], px[1], px[2], 255]);
        }
        let size = tiny_skia::IntSize::from_wh(self.width, self.height).expect("non-empty image");
        Pixmap::from_vec(rgba, size)
            .expect("buffer matches size")
            .encode_png()
            .expect("PNG encoding of an in-memory pixmap")
    }

    /// Tiles images (all of the same size) into rows of `cols`, with a
    /// `gap`-pixel dark border.
    pub fn grid(images: &[Image], cols: usize, gap: u32) -> Image {
        let (w, h) = images.first().map_or((1, 1), |i| (i.width, i.height));
        let cols = cols.clamp(1, images.len().max(1));
        let rows = images.len().div_ceil(cols).max(1);
        let (gw, gh) = (cols as u32 * (w + gap) + gap, rows as u32 * (h + gap) + gap);
        let mut rgb = vec![30u8; (gw * gh * 3) as usize];
        for (k, img) in images.iter().enumerate() {
            let (r, c) = ((k / cols) as u32, (k % cols) as u32);
            let (x0, y0) = (gap + c * (w + gap), gap + r * (h + gap));
            for y in 0..img.height.min(h) {
                let src = (y * img.width * 3) as usize;
                let dst = (((y0 + y) * gw + x0) * 3) as usize;
                let n = (img.width.min(w) * 3) as usize;
                rgb[dst..dst + n].copy_from_slice(&img.rgb[src..src + n]);
            }
        }
        Image {
            width: gw,
            height: gh,
            rgb,
        }
    }

    /// Mean absolute difference per channel to another image of the same size.
    pub fn mean_abs_diff(&self, other: &Image) -> f64 {
        let s: u64 = self
            .rgb
            .iter()
            .zip(&other.rgb)
            .map(|(a, b)| u64::from(a.abs_diff(*b)))
            .sum();
        s as f64 / self.rgb.len().max(1) as f64
    }
}

/// Where a camera looks: the world point at the image centre, the half width
/// of the square it sees (metres) and its rotation (radians).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Camera {
    /// World point at the centre of the image.
    pub center: [f32; 2],
    /// Half the side of the viewed square, metres.
    pub half_width: f32,
    /// Camera roll, radians.
    pub rotation: f32,
}

impl Camera {
    /// The default scene camera: the whole table, a small margin around it.
    pub fn scene() -> Self {
        Self {
            center: [0.0, 0.0],
            half_width: TABLE_HALF + 0.02,
            rotation: 0.0,
        }
    }

    /// A wrist camera centred on an effector.
    pub fn wrist(at: [f32; 2]) -> Self {
        Self {
            center: at,
            half_width: 0.1,
            rotation: 0.0,
        }
    }

    fn transform(&self, size: u32) -> Transform {
        let w = size as f32;
        let s = w / (2.0 * self.half_width);
        let (sn, cs) = self.rotation.sin_cos();
        let [cx, cy] = self.center;
        Transform::from_row(
            s * cs,
            s * sn,
            s * sn,
            -s * cs,
            w / 2.0 - s * (cs * cx + sn * cy),
            w / 2.0 - s * (sn * cx - cs * cy),
        )
    }
}

/// Table surface pattern.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub enum Texture {
    /// Plain (the training distribution).
    #[default]
    Plain,
    /// Stripes of this period and contrast.
    Stripes {
        /// Period (m).
        period: f32,
        /// Contrast (0–1).
        contrast: f32,
    },
    /// A checkerboard of this period and contrast, tinted.
    Checker {
        /// Period (m).
        period: f32,
        /// Contrast (0–1).
        contrast: f32,
        /// Colour of the light squares (RGB); the dark ones are it times `1 − contrast`.
        tint: [u8; 3],
    },
}

/// Photometric conditions of a camera.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Look {
    /// Brightness multiplier.
    pub brightness: f32,
    /// Per-channel colour cast multipliers.
    pub tint: [f32; 3],
    /// Table pattern.
    pub texture: Texture,
    /// Standard deviation of additive Gaussian pixel noise (0–255 scale).
    pub noise: f32,
}

impl Default for Look {
    fn default() -> Self {
        Self {
            brightness: 1.0,
            tint: [1.0, 1.0, 1.0],
            texture: Texture::Plain,
            noise: 0.0,
        }
    }
}

/// A drawing primitive in world coordinates.
#[derive(Debug, Clone, PartialEq)]
pub enum Prim {
    /// A filled polygon.
    Poly {
        /// Vertices (m).
        pts: Vec<[f32; 2]>,
        /// Fill colour (RGB).
        color: [u8; 3],
        /// Opacity (0–1).
        alpha: f32,
    },
    /// A filled disc.
    Disc {
        /// Centre (m).
        c: [f32; 2],
        /// Radius (m).
        r: f32,
        /// Fill colour (RGB).
        color: [u8; 3],
        /// Opacity (0–1).
        alpha: f32,
    },
    /// A circle outline.
    Ring {
        /// Centre (m).
        c: [f32; 2],
        /// Radius (m).
        r: f32,
        /// Stroke width (m).
        width: f32,
        /// Stroke colour (RGB).
        color: [u8; 3],
    },
    /// A polygon outline.
    Outline {
        /// Vertices (m).
        pts: Vec<[f32; 2]>,
        /// Stroke width (m).
        width: f32,
        /// Stroke colour (RGB).
        color: [u8; 3],
    },
}

/// Colours of the scene.
pub const TABLE_COLOR: [u8; 3] = [196, 170, 130];
const FLOOR_COLOR: [u8; 3] = [60, 60, 66];
/// Colour of the left effector.
pub const LEFT_COLOR: [u8; 3] = [40, 40, 40];
/// Colour of the right effector.
pub const RIGHT_COLOR: [u8; 3] = [90, 90, 160];

fn color(c: [u8; 3], alpha: f32) -> Color {
    Color::from_rgba8(
        c[0],
        c[1],
        c[2],
        (alpha.clamp(0.0, 1.0) * 255.0).round() as u8,
    )
}

/// World-frame corner polygons of each box of an object (or its disc).
pub fn object_prims(world: &World, i: usize, out: &mut Vec<Prim>) {
    let o = &world.objects[i];
    match &o.spec.shape {
        ShapeDesc::Boxes(boxes) => {
            for [cx, cy, hx, hy] in boxes {
                let pts = [[-hx, -hy], [*hx, -hy], [*hx, *hy], [-hx, *hy]]
                    .map(|[x, y]| world.object_point(i, [cx + x, cy + y]))
                    .to_vec();
                out.push(Prim::Poly {
                    pts,
                    color: o.spec.color,
                    alpha: 1.0,
                });
            }
        }
        ShapeDesc::Disc(r) => out.push(Prim::Disc {
            c: world.object_point(i, [0.0, 0.0]),
            r: *r,
            color: o.spec.color,
            alpha: 1.0,
        }),
    }
    if o.lifted {
        // A held, lifted object casts a shadow-like outline.
        if let ShapeDesc::Boxes(boxes) = &o.spec.shape {
            for [cx, cy, hx, hy] in boxes {
                let pts = [[-hx, -hy], [*hx, -hy], [*hx, *hy], [-hx, *hy]]
                    .map(|[x, y]| world.object_point(i, [cx + x, cy + y]))
                    .to_vec();
                out.push(Prim::Outline {
                    pts,
                    width: 0.004,
                    color: [250, 250, 250],
                });
            }
        }
    }
}

/// The two effectors: a disc with two jaws whose gap shows the gripper.
pub fn effector_prims(world: &World, out: &mut Vec<Prim>) {
    for (e, eff) in world.effectors.iter().enumerate() {
        let [x, y, th] = eff.pose;
        let col = if e == 0 { LEFT_COLOR } else { RIGHT_COLOR };
        out.push(Prim::Disc {
            c: [x, y],
            r: HAND_RADIUS,
            color: col,
            alpha: 0.85,
        });
        // Jaws along the effector's x axis; closed jaws sit close together.
        let gap = HAND_RADIUS * (1.3 - 0.8 * eff.grip);
        let (s, c) = th.sin_cos();
        for side in [-1.0f32, 1.0] {
            let (jx, jy) = (x + side * gap * c, y + side * gap * s);
            let (hl, hw) = (0.006, 0.016);
            let pts = [[-hl, -hw], [hl, -hw], [hl, hw], [-hl, hw]]
                .map(|[u, v]| [jx + u * c - v * s, jy + u * s + v * c])
                .to_vec();
            out.push(Prim::Poly {
                pts,
                color: [20, 20, 20],
                alpha: 1.0,
            });
        }
    }
}

/// Draws primitives into reusable pixmaps.
pub struct Renderer {
    pixmap: Pixmap,
}

impl Renderer {
    /// A renderer for `size × size` images.
    pub fn new(size: u32) -> Self {
        Self {
            pixmap: Pixmap::new(size.max(1), size.max(1)).expect("non-zero size"),
        }
    }

    /// Renders `prims` (in order) through `camera` under `look`, adding
    /// `look.noise` with `rng`.
    pub fn render<R: Rng>(
        &mut self,
        prims: &[Prim],
        camera: &Camera,
        look: &Look,
        rng: &mut R,
    ) -> Image {
        let size = self.pixmap.width();
        let t = camera.transform(size);
        self.pixmap.fill(color(FLOOR_COLOR, 1.0));
        let mut paint = Paint {
            anti_alias: true,
            ..Paint::default()
        };
        // Table and its pattern.
        let table =
            Rect::from_ltrb(-TABLE_HALF, -TABLE_HALF, TABLE_HALF, TABLE_HALF).expect("valid");
        paint.set_color(color(TABLE_COLOR, 1.0));
        self.pixmap.fill_rect(table, &paint, t, None);
        match look.texture {
            Texture::Plain => {}
            Texture::Stripes { period, contrast } => {
                let dark = TABLE_COLOR.map(|v| (f32::from(v) * (1.0 - contrast)) as u8);
                paint.set_color(color(dark, 1.0));
                let mut x = -TABLE_HALF;
                while x < TABLE_HALF {
                    if let Some(r) = Rect::from_ltrb(
                        x,
                        -TABLE_HALF,
                        (x + period / 2.0).min(TABLE_HALF),
                        TABLE_HALF,
                    ) {
                        self.pixmap.fill_rect(r, &paint, t, None);
                    }
                    x += period;
                }
            }
            Texture::Checker {
                period,
                contrast,
                tint,
            } => {
                let dark = tint.map(|v| (f32::from(v) * (1.0 - contrast)) as u8);
                paint.set_color(color(tint, 1.0));
                self.pixmap.fill_rect(table, &paint, t, None);
                paint.set_color(color(dark, 1.0));
                let n = (2.0 * TABLE_HALF / period).ceil() as i32;
                for i in 0..n {
                    for j in 0..n {
                        if (i + j) % 2 == 0 {
                            let x0 = -TABLE_HALF + i as f32 * period;
                            let y0 = -TABLE_HALF + j as f32 * period;
                            if let Some(r) = Rect::from_ltrb(
                                x0,
                                y0,
                                (x0 + period).min(TABLE_HALF),
                                (y0 + period).min(TABLE_HALF),
                            ) {
                                self.pixmap.fill_rect(r, &paint, t, None);
                            }
                        }
                    }
                }
            }
        }
        for p in prims {
            match p {
                Prim::Poly {
                    pts,
                    color: c,
                    alpha,
                } => {
                    if let Some(path) = polygon(pts) {
                        paint.set_color(color(*c, *alpha));
                        self.pixmap
                            .fill_path(&path, &paint, FillRule::Winding, t, None);
                    }
                }
                Prim::Disc {
                    c,
                    r,
                    color: col,
                    alpha,
                } => {
                    if let Some(path) = PathBuilder::from_circle(c[0], c[1], *r) {
                        paint.set_color(color(*col, *alpha));
                        self.pixmap
                            .fill_path(&path, &paint, FillRule::Winding, t, None);
                    }
                }
                Prim::Ring {
                    c,
                    r,
                    width,
                    color: col,
                } => {
                    if let Some(path) = PathBuilder::from_circle(c[0], c[1], *r) {
                        paint.set_color(color(*col, 1.0));
                        let stroke = Stroke {
                            width: *width,
                            ..Stroke::default()
                        };
                        self.pixmap.stroke_path(&path, &paint, &stroke, t, None);
                    }
                }
                Prim::Outline {
                    pts,
                    width,
                    color: col,
                } => {
                    if let Some(path) = polygon(pts) {
                        paint.set_color(color(*col, 1.0));
                        let stroke = Stroke {
                            width: *width,
                            ..Stroke::default()
                        };
                        self.pixmap.stroke_path(&path, &paint, &stroke, t, None);
                    }
                }
            }
        }
        // Photometric perturbations and sensor noise, per pixel. The table is
        // opaque, so every pixel has alpha 255 and needs no demultiplying.
        let gain = look.tint.map(|c| c * look.brightness);
        let noise = (look.noise > 0.0).then(|| Normal::new(0.0f32, look.noise).expect("σ > 0"));
        let mut rgb = vec![0u8; (size * size * 3) as usize];
        let plain = gain == [1.0, 1.0, 1.0] && noise.is_none();
        for (px, out) in self.pixmap.pixels().iter().zip(rgb.chunks_exact_mut(3)) {
            let c = [px.red(), px.green(), px.blue()];
            if plain {
                out.copy_from_slice(&c);
                continue;
            }
            for ch in 0..3 {
                let mut v = f32::from(c[ch]) * gain[ch];
                if let Some(n) = &noise {
                    v += n.sample(rng);
                }
                // Float-to-int casts saturate: negative values become 0.
                out[ch] = (v + 0.5) as u8;
            }
        }
        Image {
            width: size,
            height: size,
            rgb,
        }
    }
}

fn polygon(pts: &[[f32; 2]]) -> Option<tiny_skia::Path> {
    let mut pb = PathBuilder::new();
    let (first, rest) = pts.split_first()?;
    pb.move_to(first[0], first[1]);
    for p in rest {
        pb.line_to(p[0], p[1]);
    }
    pb.close();
    pb.finish()
}
