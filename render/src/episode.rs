//! Animated GIFs of simulated episodes: every voxel of every object drawn as
//! the quadrilateral its four corner points make at that step, in
//! [`material_rgb`]'s colours, on a white background with light grid lines
//! every [`GRID_CELLS`] voxels of the world (so motion shows).
//!
//! The camera follows one object (the robot): its centre of mass (the mean of
//! its points) sits at the middle of the frame horizontally and at
//! [`View::FOLLOW_HEIGHT`] of the frame's height from the bottom. World `y`
//! points up; pixel row 0 is the top of the frame. Terrain and other objects
//! are drawn first, robots over them, each object's voxels in its own order.
//!
//! Actuator voxels are shaded by how far they are actuated at that step
//! ([`actuation_shade`]): darker while contracted, lighter while expanded,
//! their material's own colour near neutral, so a gait's rhythm shows.
//!
//! A caption ([`crate::caption`]: task, control step, return so far) is
//! drawn over the top-left corner unless turned off.
//!
//! A design that takes several steps (CuCo's growth) comes first: each
//! canvas with a voxel in it, before the body exists in the world, as a
//! grid of cells ([`draw_design`]), each shown [`DESIGN_DELAY_CS`].
//!
//! Frames are palette images, drawn straight into palette indices with no
//! anti-aliasing, so the GIF holds exactly the colours drawn and the same
//! episode gives the same bytes.

use crate::caption::{caption_scale, draw_caption};
use crate::{material_rgb, RenderError};
use preco_sim::{Body, Material, Simulator, VOXEL_SIZE};
use std::borrow::Cow;

/// What a frame shows: `width_cells` × `height_cells` voxels of the world at
/// `cell_px` pixels per voxel.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct View {
    /// Pixels per voxel edge.
    pub cell_px: u32,
    /// Frame width in voxels.
    pub width_cells: u32,
    /// Frame height in voxels.
    pub height_cells: u32,
}

impl Default for View {
    /// 40 × 20 voxels at 12 pixels each: 480 × 240 pixels.
    fn default() -> View {
        View {
            cell_px: 12,
            width_cells: 40,
            height_cells: 20,
        }
    }
}

impl View {
    /// Where the followed object's centre of mass sits, as a fraction of the
    /// frame's height from its bottom.
    pub const FOLLOW_HEIGHT: f64 = 0.35;

    /// Frame size in pixels, refused when 0 or beyond GIF's 65,535 or
    /// [`crate::MAX_PIXELS`].
    pub fn size_px(&self) -> Result<(u16, u16), RenderError> {
        if self.cell_px == 0 {
            return Err(RenderError::ZeroCellSize);
        }
        let (w, h) = (
            u64::from(self.cell_px) * u64::from(self.width_cells),
            u64::from(self.cell_px) * u64::from(self.height_cells),
        );
        if w == 0 || h == 0 {
            return Err(RenderError::EmptyView {
                width_cells: self.width_cells,
                height_cells: self.height_cells,
            });
        }
        match (u16::try_from(w), u16::try_from(h)) {
            (Ok(wp), Ok(hp)) if w * h <= crate::MAX_PIXELS => Ok((wp, hp)),
            _ => Err(RenderError::TooLarge {
                width_px: w,
                height_px: h,
            }),
        }
    }
}

/// Palette index of the background.
pub const BACKGROUND: u8 = 0;
const BACKGROUND_RGB: [u8; 3] = [255, 255, 255];
/// The materials a voxel can have, in palette order after the background.
const PALETTE_MATERIALS: [Material; 5] = [
    Material::Rigid,
    Material::Soft,
    Material::HorizontalActuator,
    Material::VerticalActuator,
    Material::Fixed,
];

/// Palette index of the world grid's lines.
pub const GRID: u8 = PALETTE_MATERIALS.len() as u8 + 1;
const GRID_RGB: [u8; 3] = [225, 225, 225];
/// The world grid's spacing in voxels: lines behind everything, fixed to the
/// world, so that motion shows while the camera follows the robot.
pub const GRID_CELLS: f64 = 5.0;

/// Palette index of a caption's text ([`crate::caption`]).
pub const TEXT: u8 = GRID + 1;
const TEXT_RGB: [u8; 3] = [0, 0, 0];

/// The actuators, whose voxels are shaded by how far they are actuated
/// ([`actuation_shade`]), in palette order after the caption text.
const SHADED: [Material; 2] = [Material::HorizontalActuator, Material::VerticalActuator];
/// Shades per actuator besides its own colour: two contracted, two
/// expanded.
const SHADES: usize = 4;
/// Actuation levels (goal length over natural length) per shade step:
/// within ±0.125 of 1 a voxel keeps its material's colour, ±0.125–0.375 is
/// one step, beyond is two (a task's actions span 0.6–1.6).
const LEVELS_PER_SHADE: f64 = 0.25;

/// The GIF's global palette: the background, then [`PALETTE_MATERIALS`],
/// then the grid and the caption text, then [`SHADES`] shades of each
/// actuator (darker contracted, lighter expanded): 16 entries (a GIF
/// palette holds a power of two).
pub fn palette() -> Vec<u8> {
    let mut p = BACKGROUND_RGB.to_vec();
    for m in PALETTE_MATERIALS {
        p.extend(material_rgb(m));
    }
    p.extend(GRID_RGB);
    p.extend(TEXT_RGB);
    for m in SHADED {
        let rgb = material_rgb(m);
        for step in [-2i32, -1, 1, 2] {
            p.extend(rgb.map(|c| shaded_channel(c, step)));
        }
    }
    debug_assert_eq!(p.len(), 16 * 3);
    p
}

/// One colour channel `step` shades from the material's: each contracted
/// step takes 30 % of the way to black, each expanded one 35 % of the way
/// to white.
fn shaded_channel(c: u8, step: i32) -> u8 {
    let c = f64::from(c);
    let v = if step < 0 {
        c * (1.0 - 0.3 * f64::from(-step))
    } else {
        c + (255.0 - c) * 0.35 * f64::from(step)
    };
    v.round() as u8
}

/// Palette index of a voxel's material.
pub fn palette_index(material: Material) -> u8 {
    PALETTE_MATERIALS
        .iter()
        .position(|m| *m == material)
        .map_or(BACKGROUND, |i| i as u8 + 1)
}

/// Palette index of an actuator voxel of `material` at actuation `level`
/// (its driven edges' goal length over their natural length,
/// [`Simulator::actuation_level`]): the material's own colour near 1,
/// darker when contracted, lighter when expanded. Any other material, or a
/// level that is not finite, is its material's colour.
pub fn actuation_shade(material: Material, level: f64) -> u8 {
    let base = palette_index(material);
    let Some(m) = SHADED.iter().position(|s| *s == material) else {
        return base;
    };
    if !level.is_finite() {
        return base;
    }
    let step = ((level - 1.0) / LEVELS_PER_SHADE).round().clamp(-2.0, 2.0) as i32;
    // Shades in palette order: -2, -1, +1, +2.
    let slot = match step {
        0 => return base,
        s if s < 0 => (s + 2) as usize,
        s => (s + 1) as usize,
    };
    TEXT + 1 + (m * SHADES + slot) as u8
}

/// Draws the simulator's current state into `pixels` (palette indices, row
/// major, `view.size_px()`), the camera on object `follow`.
pub fn draw_frame(
    sim: &Simulator,
    follow: usize,
    view: &View,
    pixels: &mut Vec<u8>,
) -> Result<(), RenderError> {
    let (w, h) = view.size_px()?;
    let (w, h) = (usize::from(w), usize::from(h));
    pixels.clear();
    pixels.resize(w * h, BACKGROUND);
    let model = sim.model();
    let points = sim.point_state();
    let followed = model.objects.get(follow).ok_or(RenderError::NoSuchObject {
        object: follow,
        objects: model.objects.len(),
    })?;
    let n = followed.points.len().max(1) as f64;
    let cx = points.x[followed.points.clone()].iter().sum::<f64>() / n;
    let cy = points.y[followed.points.clone()].iter().sum::<f64>() / n;
    let scale = f64::from(view.cell_px) / VOXEL_SIZE;
    let left = cx - w as f64 / scale / 2.0;
    let bottom = cy - h as f64 / scale * View::FOLLOW_HEIGHT;
    let to_px = |p: usize| {
        (
            (points.x[p] - left) * scale,
            h as f64 - (points.y[p] - bottom) * scale,
        )
    };
    draw_grid(left, bottom, scale, w, h, pixels);
    let objects = || model.objects.iter().enumerate();
    let robots_last = objects()
        .filter(|(_, o)| !o.is_robot)
        .chain(objects().filter(|(_, o)| o.is_robot));
    for (index, object) in robots_last {
        for (v, voxel) in object.voxels.iter().enumerate() {
            let corners = voxel.points.map(to_px);
            let colour = match sim.actuation_level(index, v) {
                Some(level) => actuation_shade(voxel.material, level),
                None => palette_index(voxel.material),
            };
            fill_quad(&corners, colour, w, h, pixels);
        }
    }
    Ok(())
}

/// Draws a design canvas, the body as designed so far (before it exists in
/// the world): its cells at `view.cell_px` pixels each, centred across the
/// frame with the bottom row on the line the camera keeps a robot's centre
/// at ([`View::FOLLOW_HEIGHT`]). Every cell has a one-pixel grid border;
/// an empty cell is background inside it, any other its material's colour.
/// A canvas larger than the frame is clipped.
pub fn draw_design(canvas: &Body, view: &View, pixels: &mut Vec<u8>) -> Result<(), RenderError> {
    let (w, h) = view.size_px()?;
    let (w, h) = (usize::from(w), usize::from(h));
    pixels.clear();
    pixels.resize(w * h, BACKGROUND);
    let cell = view.cell_px as i64;
    let (cols, rows) = (canvas.width() as i64, canvas.height() as i64);
    let left = (w as i64 - cols * cell) / 2;
    let bottom = h as i64 - (h as f64 * View::FOLLOW_HEIGHT).round() as i64;
    let top = bottom - rows * cell;
    for r in 0..rows {
        for c in 0..cols {
            let material = canvas.get(r as usize, c as usize);
            let inside = match material {
                Material::Empty => BACKGROUND,
                m => palette_index(m),
            };
            let (x0, y0) = (left + c * cell, top + r * cell);
            for y in y0.max(0)..(y0 + cell).min(h as i64) {
                for x in x0.max(0)..(x0 + cell).min(w as i64) {
                    let border = x == x0 || y == y0 || x == x0 + cell - 1 || y == y0 + cell - 1;
                    pixels[y as usize * w + x as usize] = if border { GRID } else { inside };
                }
            }
        }
    }
    Ok(())
}

/// One-pixel lines at every [`GRID_CELLS`] voxels of world x and y: the
/// pixel column (row) whose span holds such a line.
fn draw_grid(left: f64, bottom: f64, scale: f64, w: usize, h: usize, pixels: &mut [u8]) {
    let step = GRID_CELLS * VOXEL_SIZE;
    // The pixel holding world coordinate v, if inside [0, n).
    let line_pixels = |origin: f64, n: usize| {
        let first = (origin / step).ceil() as i64;
        let last = ((origin + n as f64 / scale) / step).floor() as i64;
        (first..=last)
            .map(move |k| ((k as f64 * step - origin) * scale).floor())
            .filter(move |p| *p >= 0.0 && *p < n as f64)
            .map(|p| p as usize)
    };
    for x in line_pixels(left, w) {
        for row in 0..h {
            pixels[row * w + x] = GRID;
        }
    }
    for y in line_pixels(bottom, h) {
        let row = h - 1 - y;
        pixels[row * w..(row + 1) * w].fill(GRID);
    }
}

/// Fills the polygon `corners` (pixel coordinates) by the even-odd rule,
/// sampling pixel centres; what lies outside the frame is clipped.
fn fill_quad(corners: &[(f64, f64); 4], colour: u8, w: usize, h: usize, pixels: &mut [u8]) {
    let (mut y_lo, mut y_hi) = (f64::INFINITY, f64::NEG_INFINITY);
    let (mut x_lo, mut x_hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for &(x, y) in corners {
        y_lo = y_lo.min(y);
        y_hi = y_hi.max(y);
        x_lo = x_lo.min(x);
        x_hi = x_hi.max(x);
    }
    if !(y_hi >= 0.0 && y_lo < h as f64 && x_hi >= 0.0 && x_lo < w as f64) {
        return; // off the frame, or not finite
    }
    // Rows whose centre `row + 0.5` lies in [y_lo, y_hi], within the frame.
    let first_row = (y_lo - 0.5).ceil().max(0.0);
    let last_row = (y_hi - 0.5).floor().min(h as f64 - 1.0);
    if first_row > last_row {
        return;
    }
    let mut crossings = [0.0f64; 4];
    for row in first_row as usize..=last_row as usize {
        let yc = row as f64 + 0.5;
        let mut n = 0;
        for i in 0..4 {
            let (x0, y0) = corners[i];
            let (x1, y1) = corners[(i + 1) % 4];
            // Half-open in y, so a vertex on the scanline counts once.
            if (y0 <= yc) != (y1 <= yc) {
                crossings[n] = x0 + (yc - y0) / (y1 - y0) * (x1 - x0);
                n += 1;
            }
        }
        let xs = &mut crossings[..n];
        xs.sort_by(f64::total_cmp);
        for pair in xs.chunks_exact(2) {
            let start = (pair[0] - 0.5).ceil().max(0.0) as usize;
            let end = (pair[1] - 0.5).ceil().min(w as f64) as usize;
            if start < end {
                pixels[row * w + start..row * w + end].fill(colour);
            }
        }
    }
}

/// How long each design frame is shown, in hundredths of a second: a design
/// takes a handful of steps, each worth a look.
pub const DESIGN_DELAY_CS: u16 = 25;

/// An animated GIF being recorded, state by state, in memory: the first
/// state, every `every`th after it and the last become frames, after a
/// frame for each design canvas recorded before them.
pub struct EpisodeGif {
    view: View,
    size: (u16, u16),
    delay_cs: u16,
    every: u32,
    encoder: gif::Encoder<Vec<u8>>,
    pixels: Vec<u8>,
    /// Whether [`EpisodeGif::record`]'s captions are drawn.
    captions: bool,
    /// The first error [`EpisodeGif::watch`] met; `finish` returns it.
    failed: Option<RenderError>,
    /// States recorded so far.
    seen: u64,
    /// `pixels` holds a state drawn but not yet in the GIF.
    pending: bool,
    frames: usize,
}

impl EpisodeGif {
    /// The frame delay of `preco render`'s GIFs, in hundredths of a second.
    pub const DEFAULT_DELAY_CS: u16 = 4;
    /// `preco render` keeps every this-many-th state (and the last).
    pub const DEFAULT_EVERY: u32 = 2;

    /// A GIF of the default view at the default delay and stride: what
    /// `preco render` writes without flags, and what the dashboard serves.
    pub fn with_defaults() -> Result<EpisodeGif, RenderError> {
        EpisodeGif::new(View::default(), Self::DEFAULT_DELAY_CS, Self::DEFAULT_EVERY)
    }

    /// A GIF of `view`'s frames, each shown for `delay_cs` hundredths of a
    /// second, looping forever, keeping every `every`th state (0 is read as
    /// 1).
    pub fn new(view: View, delay_cs: u16, every: u32) -> Result<EpisodeGif, RenderError> {
        let size = view.size_px()?;
        let mut encoder = gif::Encoder::new(Vec::new(), size.0, size.1, &palette())?;
        encoder.set_repeat(gif::Repeat::Infinite)?;
        Ok(EpisodeGif {
            view,
            size,
            delay_cs,
            every: every.max(1),
            encoder,
            pixels: Vec::new(),
            captions: true,
            failed: None,
            seen: 0,
            pending: false,
            frames: 0,
        })
    }

    /// The same GIF with no captions: frames show the world only.
    pub fn without_captions(mut self) -> EpisodeGif {
        self.captions = false;
        self
    }

    /// Records the simulator's current state, the camera on object
    /// `follow`, with `caption` over the frame's top-left corner (unless
    /// captions are off, or it is empty). Every state is drawn, so that
    /// [`EpisodeGif::finish`] can end on the last one whatever `every` is.
    pub fn record(
        &mut self,
        sim: &Simulator,
        follow: usize,
        caption: &str,
    ) -> Result<(), RenderError> {
        draw_frame(sim, follow, &self.view, &mut self.pixels)?;
        if self.captions {
            let (w, h) = (usize::from(self.size.0), usize::from(self.size.1));
            let scale = caption_scale(self.view.cell_px);
            draw_caption(caption, scale, w, h, &mut self.pixels);
        }
        self.pending = true;
        if self.seen.is_multiple_of(u64::from(self.every)) {
            self.keep()?;
        }
        self.seen += 1;
        Ok(())
    }

    /// [`EpisodeGif::record`] for a watcher that cannot fail: the first
    /// error stops the recording and is returned by [`EpisodeGif::finish`].
    pub fn watch(&mut self, sim: &Simulator, follow: usize, caption: &str) {
        if self.failed.is_none() {
            self.failed = self.record(sim, follow, caption).err();
        }
    }

    /// Records a design canvas as a frame of its own, shown
    /// [`DESIGN_DELAY_CS`] whatever the GIF's delay and stride (a canvas
    /// with no voxel is skipped: it shows nothing). Design frames come
    /// before the episode's: one recorded after a world state is refused.
    pub fn record_design(&mut self, canvas: &Body, caption: &str) -> Result<(), RenderError> {
        if self.seen > 0 {
            return Err(RenderError::DesignAfterEpisode);
        }
        if canvas.voxel_count() == 0 {
            return Ok(());
        }
        draw_design(canvas, &self.view, &mut self.pixels)?;
        if self.captions {
            let (w, h) = (usize::from(self.size.0), usize::from(self.size.1));
            let scale = caption_scale(self.view.cell_px);
            draw_caption(caption, scale, w, h, &mut self.pixels);
        }
        self.pending = true;
        self.keep_for(DESIGN_DELAY_CS)
    }

    /// [`EpisodeGif::record_design`] for a watcher that cannot fail, as
    /// [`EpisodeGif::watch`].
    pub fn watch_design(&mut self, canvas: &Body, caption: &str) {
        if self.failed.is_none() {
            self.failed = self.record_design(canvas, caption).err();
        }
    }

    /// Appends the pending state as a frame.
    fn keep(&mut self) -> Result<(), RenderError> {
        self.keep_for(self.delay_cs)
    }

    /// Appends the pending picture as a frame shown `delay_cs`.
    fn keep_for(&mut self, delay_cs: u16) -> Result<(), RenderError> {
        if !self.pending {
            return Ok(());
        }
        let frame = gif::Frame {
            width: self.size.0,
            height: self.size.1,
            delay: delay_cs,
            buffer: Cow::Borrowed(&self.pixels),
            ..gif::Frame::default()
        };
        self.encoder.write_frame(&frame)?;
        self.pending = false;
        self.frames += 1;
        Ok(())
    }

    /// Frames in the GIF so far (the last state joins in `finish`).
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// The finished GIF's bytes, the last state recorded included, and its
    /// frame count; refused when nothing was recorded, or with the error
    /// that stopped [`EpisodeGif::watch`].
    pub fn finish(mut self) -> Result<(Vec<u8>, usize), RenderError> {
        if let Some(e) = self.failed.take() {
            return Err(e);
        }
        self.keep()?;
        if self.frames == 0 {
            return Err(RenderError::NoFrames);
        }
        let frames = self.frames;
        let bytes = self
            .encoder
            .into_inner()
            .map_err(|source| RenderError::Io {
                action: "finish".into(),
                path: "the GIF in memory".into(),
                source,
            })?;
        Ok((bytes, frames))
    }
}
