//! A line of text over the top-left corner of an episode frame: the task, the
//! control step and the return so far, so a GIF says what it shows.
//!
//! Glyphs are the public-domain 8 × 8 bitmap font of the `font8x8` crate
//! (printable ASCII; anything else is drawn as `?`), each glyph pixel a
//! `scale` × `scale` square, on a box of the background colour with
//! [`PAD`] glyph pixels around the text. Text that does not fit the frame is
//! cut at the frame's edge.

use crate::episode::{BACKGROUND, TEXT};

/// Glyph edge in font pixels.
const GLYPH: usize = 8;
/// Space around the text inside its box, in font pixels.
pub const PAD: usize = 2;

/// The caption of an episode's frame: the task, the control step and the
/// return so far (two decimals).
pub fn episode_caption(task: &str, control_step: usize, total_return: f64) -> String {
    format!("{task}  step {control_step}  return {total_return:.2}")
}

/// The caption of a design frame: the task and how many design steps of
/// how many made the canvas.
pub fn design_caption(task: &str, design_step: usize, design_steps: usize) -> String {
    format!("{task}  design {design_step}/{design_steps}")
}

/// The caption scale for a view of `cell_px` pixels per voxel: font pixels
/// grow with the voxels, one screen pixel each up to 15 px per voxel.
pub fn caption_scale(cell_px: u32) -> usize {
    (cell_px as usize / 8).max(1)
}

/// The size `text` takes at `scale` with its box: (width, height) in pixels.
pub fn caption_size(text: &str, scale: usize) -> (usize, usize) {
    let chars = text.chars().count();
    ((chars * GLYPH + 2 * PAD) * scale, (GLYPH + 2 * PAD) * scale)
}

/// Draws `text` at the top-left of a `w` × `h` frame of palette indices.
pub fn draw_caption(text: &str, scale: usize, w: usize, h: usize, pixels: &mut [u8]) {
    if text.is_empty() || scale == 0 {
        return;
    }
    let (box_w, box_h) = caption_size(text, scale);
    let (box_w, box_h) = (box_w.min(w), box_h.min(h));
    for row in pixels.chunks_exact_mut(w).take(box_h) {
        row[..box_w].fill(BACKGROUND);
    }
    for (i, c) in text.chars().enumerate() {
        let glyph = glyph(c);
        let x0 = (PAD + i * GLYPH) * scale;
        if x0 >= box_w {
            break;
        }
        for (gy, bits) in glyph.iter().enumerate() {
            for gx in 0..GLYPH {
                // Bit 0 is the glyph's leftmost pixel.
                if bits & (1 << gx) == 0 {
                    continue;
                }
                let (px, py) = (x0 + gx * scale, (PAD + gy) * scale);
                for y in py..(py + scale).min(box_h) {
                    let start = px.min(box_w);
                    let end = (px + scale).min(box_w);
                    pixels[y * w + start..y * w + end].fill(TEXT);
                }
            }
        }
    }
}

/// The bitmap of `c`: printable ASCII as the font draws it, `?` otherwise.
fn glyph(c: char) -> [u8; 8] {
    let printable = |c: char| c.is_ascii_graphic() || c == ' ';
    let c = if printable(c) { c } else { '?' };
    font8x8::legacy::BASIC_LEGACY[c as usize]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_caption_draws_glyph_pixels_in_the_text_colour_on_a_background_box() {
        let (w, h) = (40, 20);
        let mut px = vec![3u8; w * h]; // anything but the box's colours
        draw_caption("L", 1, w, h, &mut px);
        let (bw, bh) = caption_size("L", 1);
        assert_eq!((bw, bh), (12, 12));
        // 'L' row 0 is 0x0F: glyph columns 0-3 set, 4-7 clear.
        for x in 0..4 {
            assert_eq!(px[PAD * w + PAD + x], TEXT, "row 0, column {x}");
        }
        assert_eq!(px[PAD * w + PAD + 4], BACKGROUND);
        // The box's padding is background, and beyond it the frame is untouched.
        assert_eq!(px[0], BACKGROUND);
        assert_eq!(px[bh * w], 3);
        assert_eq!(px[bw], 3);
    }

    #[test]
    fn a_caption_wider_than_the_frame_is_cut_at_its_edge_and_others_draw_as_question_marks() {
        let (w, h) = (30, 6);
        let mut px = vec![3u8; w * h];
        draw_caption("wide caption é", 2, w, h, &mut px);
        assert!(px.iter().all(|&p| p == BACKGROUND || p == TEXT));
        assert_eq!(glyph('é'), glyph('?'));
        assert_eq!(glyph('\n'), glyph('?'));
        assert_ne!(glyph('A'), glyph('?'));
    }
}
