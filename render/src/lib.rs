//! # preco-render
//!
//! Animated episodes ([`episode`]: a simulation's voxels frame by frame as a
//! GIF, the camera on the robot) and pictures of designs.
//!
//! Pictures of voxel robot designs: a [`Body`] drawn as an RGB PNG in Evolution
//! Gym's colours (see [`material_rgb`]), one square of `cell_px` × `cell_px`
//! pixels per voxel, with 1-pixel light grid lines ([`GRID_LINE_RGB`]) between
//! the cells and around the border. Row 0 of the body (its top row) is drawn at
//! the top of the picture.
//!
//! An image of a `width` × `height` body is
//! `width * (cell_px + 1) + 1` pixels wide and `height * (cell_px + 1) + 1`
//! pixels tall ([`image_size`]); cell `(row, col)` covers the pixels
//! `x in col * (cell_px + 1) + 1 ..= col * (cell_px + 1) + cell_px` and likewise
//! for `y` with `row` ([`cell_origin`] gives the top-left pixel).
//!
//! ```
//! use preco_render::{design_png, image_size};
//! use preco_sim::Body;
//!
//! let body = Body::from_codes(&[vec![3, 0, 4], vec![1, 2, 1]]).unwrap();
//! let png_bytes = design_png(&body, 10)?;
//! assert_eq!(&png_bytes[..8], b"\x89PNG\r\n\x1a\n");
//! assert_eq!(image_size(&body, 10)?, (34, 23));
//! # Ok::<(), preco_render::RenderError>(())
//! ```

#![warn(missing_docs)]

pub mod caption;
pub mod episode;

pub use episode::{EpisodeGif, View};
use preco_sim::{Body, Material};
use std::io;
use std::path::{Path, PathBuf};
use thiserror::Error;

/// Colour of the 1-pixel grid lines between cells and around the border.
pub const GRID_LINE_RGB: [u8; 3] = [224, 224, 224];

/// Largest picture [`design_png`] will draw, in pixels (width × height).
/// About 200 MB of raw RGB; larger requests fail with [`RenderError::TooLarge`].
pub const MAX_PIXELS: u64 = 1 << 26;

/// Why a design could not be drawn or written.
#[derive(Debug, Error)]
pub enum RenderError {
    /// `cell_px` was 0.
    #[error("cell size must be at least 1 pixel (got 0)")]
    ZeroCellSize,
    /// The body has no rows or no columns.
    #[error("cannot draw a body with no cells ({width}x{height})")]
    EmptyBody {
        /// Body width in cells.
        width: usize,
        /// Body height in cells.
        height: usize,
    },
    /// The picture would exceed [`MAX_PIXELS`] (or PNG's size limits).
    #[error(
        "picture of {width_px}x{height_px} pixels is too large (at most {max} pixels)",
        max = MAX_PIXELS
    )]
    TooLarge {
        /// Width the picture would have, in pixels.
        width_px: u64,
        /// Height the picture would have, in pixels.
        height_px: u64,
    },
    /// The PNG encoder failed.
    #[error("PNG encoding failed: {0}")]
    Encode(#[from] png::EncodingError),
    /// The GIF encoder failed.
    #[error("GIF encoding failed: {0}")]
    EncodeGif(#[from] gif::EncodingError),
    /// An episode view of no voxels.
    #[error("a view must be at least 1x1 voxels (got {width_cells}x{height_cells})")]
    EmptyView {
        /// Width asked for, in voxels.
        width_cells: u32,
        /// Height asked for, in voxels.
        height_cells: u32,
    },
    /// The camera was to follow an object the simulator does not have.
    #[error("object {object} does not exist (the simulator has {objects})")]
    NoSuchObject {
        /// The index asked for.
        object: usize,
        /// How many objects there are.
        objects: usize,
    },
    /// The evaluation's body is invalid, so its episode never reaches the
    /// control stage and has nothing to draw.
    #[error("{task}: the evaluation's body is invalid (no actuator, or not one connected part: {body}), so it never moves and there is nothing to render")]
    InvalidBody {
        /// The task.
        task: String,
        /// The body's material codes, row by row.
        body: String,
    },
    /// A design canvas recorded after the episode's world states began.
    #[error("a design frame was recorded after the episode's first world state")]
    DesignAfterEpisode,
    /// An episode GIF was finished before any frame was added.
    #[error("the episode has no frame to draw (the body never reached the control stage)")]
    NoFrames,
    /// Reading or writing a file failed.
    #[error("{action} {}: {source}", path.display())]
    Io {
        /// What was being done ("create", "write", "rename to ...").
        action: String,
        /// The file concerned.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: io::Error,
    },
}

/// Evolution Gym's colour of a material: empty white, rigid (38, 38, 38),
/// soft (191, 191, 191), horizontal actuator orange (253, 142, 62), vertical
/// actuator blue (109, 175, 214), fixed (0, 0, 0).
///
/// ```
/// use preco_render::material_rgb;
/// use preco_sim::Material;
/// assert_eq!(material_rgb(Material::HorizontalActuator), [253, 142, 62]);
/// ```
pub fn material_rgb(material: Material) -> [u8; 3] {
    match material {
        Material::Empty => [255, 255, 255],
        Material::Rigid => [38, 38, 38],
        Material::Soft => [191, 191, 191],
        Material::HorizontalActuator => [253, 142, 62],
        Material::VerticalActuator => [109, 175, 214],
        Material::Fixed => [0, 0, 0],
    }
}

/// Width and height in pixels of the picture of `body` at `cell_px` pixels per
/// cell: `(width * (cell_px + 1) + 1, height * (cell_px + 1) + 1)`.
///
/// Fails for `cell_px == 0`, an empty body, or a picture over [`MAX_PIXELS`].
pub fn image_size(body: &Body, cell_px: u32) -> Result<(u32, u32), RenderError> {
    if cell_px == 0 {
        return Err(RenderError::ZeroCellSize);
    }
    let (w, h) = (body.width(), body.height());
    if w == 0 || h == 0 {
        return Err(RenderError::EmptyBody {
            width: w,
            height: h,
        });
    }
    let side = |cells: usize| -> u64 {
        (cells as u64)
            .saturating_mul(u64::from(cell_px) + 1)
            .saturating_add(1)
    };
    let (width_px, height_px) = (side(w), side(h));
    let too_large = RenderError::TooLarge {
        width_px,
        height_px,
    };
    if width_px.saturating_mul(height_px) > MAX_PIXELS {
        return Err(too_large);
    }
    match (u32::try_from(width_px), u32::try_from(height_px)) {
        (Ok(wp), Ok(hp)) => Ok((wp, hp)),
        _ => Err(too_large),
    }
}

/// Top-left pixel `(x, y)` of cell `(row, col)` (row 0 = top) at `cell_px`
/// pixels per cell; the cell covers `x..x + cell_px` and `y..y + cell_px`.
pub fn cell_origin(row: usize, col: usize, cell_px: u32) -> (u64, u64) {
    let step = u64::from(cell_px) + 1;
    (col as u64 * step + 1, row as u64 * step + 1)
}

/// Raw RGB pixels (row-major, 3 bytes per pixel) of the picture of `body`,
/// with its width and height; the picture [`design_png`] encodes.
pub fn design_rgb(body: &Body, cell_px: u32) -> Result<(u32, u32, Vec<u8>), RenderError> {
    let (wp, hp) = image_size(body, cell_px)?;
    let (wp_us, hp_us, cell) = (wp as usize, hp as usize, cell_px as usize);
    // Start with grid-line colour everywhere, then fill each cell's square.
    let mut pixels: Vec<u8> = GRID_LINE_RGB
        .iter()
        .copied()
        .cycle()
        .take(wp_us * hp_us * 3)
        .collect();
    for row in 0..body.height() {
        for col in 0..body.width() {
            let rgb = material_rgb(body.get(row, col));
            let x0 = col * (cell + 1) + 1;
            let y0 = row * (cell + 1) + 1;
            for y in y0..y0 + cell {
                let start = (y * wp_us + x0) * 3;
                for px in pixels[start..start + cell * 3].chunks_exact_mut(3) {
                    px.copy_from_slice(&rgb);
                }
            }
        }
    }
    debug_assert_eq!(pixels.len(), wp_us * hp_us * 3);
    Ok((wp, hp, pixels))
}

/// Encodes the picture of `body` (`cell_px` pixels per cell) as an 8-bit RGB
/// PNG and returns the file's bytes.
///
/// Fails for `cell_px == 0`, an empty body, or a picture over [`MAX_PIXELS`].
pub fn design_png(body: &Body, cell_px: u32) -> Result<Vec<u8>, RenderError> {
    let (wp, hp, pixels) = design_rgb(body, cell_px)?;
    let mut out = Vec::new();
    {
        let mut encoder = png::Encoder::new(&mut out, wp, hp);
        encoder.set_color(png::ColorType::Rgb);
        encoder.set_depth(png::BitDepth::Eight);
        let mut writer = encoder.write_header()?;
        writer.write_image_data(&pixels)?;
        writer.finish()?;
    }
    Ok(out)
}

/// Writes the picture of `body` as a PNG file at `path`, atomically: the bytes
/// go to a temporary file in the same directory, which is synced and then
/// renamed onto `path` ([`preco_fsio::write_atomic`]), so readers see either
/// the old file or the whole new one.
///
/// ```no_run
/// use preco_sim::Body;
/// let body = Body::from_codes(&[vec![3, 3], vec![1, 1]]).unwrap();
/// preco_render::write_design_png(&body, "robot.png", 16)?;
/// # Ok::<(), preco_render::RenderError>(())
/// ```
pub fn write_design_png(
    body: &Body,
    path: impl AsRef<Path>,
    cell_px: u32,
) -> Result<(), RenderError> {
    write_picture(path, &design_png(body, cell_px)?)
}

/// Writes a finished GIF (or any picture's bytes) to `path` atomically: a
/// reader sees the old file or the whole new one.
pub fn write_picture(path: impl AsRef<Path>, bytes: &[u8]) -> Result<(), RenderError> {
    preco_fsio::write_atomic(path.as_ref(), bytes).map_err(|e| RenderError::Io {
        action: e.action.to_string(),
        path: e.path,
        source: e.source,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::fs;
    use std::io::Cursor;

    fn decode(bytes: &[u8]) -> (u32, u32, png::ColorType, Vec<u8>) {
        let decoder = png::Decoder::new(Cursor::new(bytes));
        let mut reader = decoder.read_info().expect("valid PNG header");
        let mut buf = vec![0; reader.output_buffer_size().expect("buffer size")];
        let info = reader.next_frame(&mut buf).expect("valid PNG frame");
        buf.truncate(info.buffer_size());
        (info.width, info.height, info.color_type, buf)
    }

    fn pixel(buf: &[u8], width: u32, x: u64, y: u64) -> [u8; 3] {
        let i = ((y * u64::from(width) + x) * 3) as usize;
        [buf[i], buf[i + 1], buf[i + 2]]
    }

    fn sample_body() -> Body {
        // Every material once, plus a wide-enough grid to catch row/col swaps.
        Body::from_codes(&[vec![0, 1, 2, 3], vec![4, 5, 3, 0], vec![1, 1, 4, 2]]).unwrap()
    }

    #[test]
    fn decoded_png_has_size_and_cell_colours() {
        let body = sample_body();
        let cell_px = 7;
        let bytes = design_png(&body, cell_px).unwrap();
        let (w, h, color, buf) = decode(&bytes);
        assert_eq!(color, png::ColorType::Rgb);
        assert_eq!((w, h), (4 * 8 + 1, 3 * 8 + 1));
        assert_eq!((w, h), image_size(&body, cell_px).unwrap());
        for row in 0..body.height() {
            for col in 0..body.width() {
                let (x0, y0) = cell_origin(row, col, cell_px);
                let expected = material_rgb(body.get(row, col));
                let centre = (x0 + u64::from(cell_px) / 2, y0 + u64::from(cell_px) / 2);
                assert_eq!(
                    pixel(&buf, w, centre.0, centre.1),
                    expected,
                    "centre of cell ({row}, {col})"
                );
                // Corners of the cell too, and the grid line just above-left.
                assert_eq!(pixel(&buf, w, x0, y0), expected);
                let last = u64::from(cell_px) - 1;
                assert_eq!(pixel(&buf, w, x0 + last, y0 + last), expected);
                assert_eq!(pixel(&buf, w, x0 - 1, y0 - 1), GRID_LINE_RGB);
            }
        }
        // Spot checks by hand: row 0 is the top row.
        assert_eq!(pixel(&buf, w, 1 + 3, 1 + 3), [255, 255, 255]); // (0,0) empty
        assert_eq!(pixel(&buf, w, 8 * 3 + 4, 4), [253, 142, 62]); // (0,3) horizontal
        assert_eq!(pixel(&buf, w, 4, 8 + 4), [109, 175, 214]); // (1,0) vertical
        assert_eq!(pixel(&buf, w, 8 + 4, 8 + 4), [0, 0, 0]); // (1,1) fixed
        assert_eq!(pixel(&buf, w, 8 + 4, 16 + 4), [38, 38, 38]); // (2,1) rigid
                                                                 // Border lines.
        assert_eq!(pixel(&buf, w, 0, 0), GRID_LINE_RGB);
        assert_eq!(
            pixel(&buf, w, u64::from(w) - 1, u64::from(h) - 1),
            GRID_LINE_RGB
        );
    }

    #[test]
    fn one_pixel_cells() {
        let body = Body::from_codes(&[vec![3, 4]]).unwrap();
        let (w, h, _, buf) = decode(&design_png(&body, 1).unwrap());
        assert_eq!((w, h), (5, 3));
        assert_eq!(pixel(&buf, w, 1, 1), [253, 142, 62]);
        assert_eq!(pixel(&buf, w, 2, 1), GRID_LINE_RGB);
        assert_eq!(pixel(&buf, w, 3, 1), [109, 175, 214]);
    }

    #[test]
    fn rejects_bad_input() {
        let body = sample_body();
        assert!(matches!(
            design_png(&body, 0),
            Err(RenderError::ZeroCellSize)
        ));
        assert!(matches!(
            design_png(&Body::empty(0, 0), 4),
            Err(RenderError::EmptyBody { .. })
        ));
        assert!(matches!(
            design_png(&body, u32::MAX),
            Err(RenderError::TooLarge { .. })
        ));
        let err = design_png(&body, 100_000).unwrap_err();
        assert!(err.to_string().contains("too large"), "{err}");
    }

    #[test]
    fn write_is_atomic_and_leaves_no_temp_file() {
        let dir = std::env::temp_dir().join(format!("preco-render-test-{}", std::process::id()));
        fs::create_dir_all(&dir).unwrap();
        let path = dir.join("robot.png");
        fs::write(&path, b"old contents").unwrap();
        let body = sample_body();
        write_design_png(&body, &path, 5).unwrap();
        let written = fs::read(&path).unwrap();
        assert_eq!(written, design_png(&body, 5).unwrap());
        let names: Vec<_> = fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names, vec![std::ffi::OsString::from("robot.png")]);

        // A missing directory is reported with the file's path.
        let bad = dir.join("no-such-dir").join("robot.png");
        let err = write_design_png(&body, &bad, 5).unwrap_err();
        assert!(matches!(err, RenderError::Io { .. }));
        assert!(err.to_string().contains("no-such-dir"), "{err}");
        fs::remove_dir_all(&dir).unwrap();
    }
}
