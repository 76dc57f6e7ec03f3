//! Episode GIFs: where a frame draws each voxel, what the GIF holds, and
//! what is refused.

use preco_render::caption::{caption_scale, draw_caption, episode_caption};
use preco_render::episode::{draw_frame, palette, palette_index, BACKGROUND, GRID, TEXT};
use preco_render::{EpisodeGif, RenderError, View};
use preco_sim::{Body, Material, Simulator, World};

/// Walker-v0's world (a fixed ground row at y = 0, x 0–99) with a 2×2 robot
/// at (1, 1): horizontal and vertical actuators on top, rigid and soft below.
fn walker_sim() -> (Simulator, usize) {
    let mut world = World::builtin("Walker-v0").unwrap();
    let body = Body::from_codes(&[vec![3, 4], vec![1, 2]]).unwrap();
    world.add_object("robot", body, None, 1, 1).unwrap();
    let sim = Simulator::new(&world).unwrap();
    let robot = sim.object_index("robot").unwrap();
    (sim, robot)
}

fn at(pixels: &[u8], view: &View, x: usize, y: usize) -> u8 {
    let w = (view.cell_px * view.width_cells) as usize;
    pixels[y * w + x]
}

#[test]
fn a_frame_puts_the_followed_robot_at_its_centre_in_its_materials_colours() {
    let (sim, robot) = walker_sim();
    let view = View::default(); // 480 x 240, 12 px per voxel
    let mut px = Vec::new();
    draw_frame(&sim, robot, &view, &mut px).unwrap();
    assert_eq!(px.len(), 480 * 240);
    // The robot spans x 0.1-0.3, y 0.1-0.3 (COM 0.2, 0.2): the frame's left
    // edge is at 0.2 - 2.0 and its bottom at 0.2 - 0.35 * 2.0, 120 px per
    // unit, so the robot covers columns 228-252 and rows 144-168.
    let h = palette_index(Material::HorizontalActuator);
    let v = palette_index(Material::VerticalActuator);
    let r = palette_index(Material::Rigid);
    let s = palette_index(Material::Soft);
    let f = palette_index(Material::Fixed);
    assert_eq!(at(&px, &view, 234, 150), h, "top-left voxel");
    assert_eq!(at(&px, &view, 246, 150), v, "top-right voxel");
    assert_eq!(at(&px, &view, 234, 162), r, "bottom-left voxel");
    assert_eq!(at(&px, &view, 246, 162), s, "bottom-right voxel");
    // Each voxel fills its 12 x 12 square exactly.
    for (x, y) in [(228, 144), (239, 155)] {
        assert_eq!(at(&px, &view, x, y), h, "corner pixel ({x}, {y})");
    }
    assert_eq!(at(&px, &view, 227, 150), BACKGROUND, "left of the robot");
    assert_eq!(at(&px, &view, 240, 143), BACKGROUND, "above the robot");
    // The ground row (y 0-0.1, from x = 0) under it, nothing below it or
    // left of the world's edge.
    assert_eq!(at(&px, &view, 300, 174), f, "ground");
    assert_eq!(at(&px, &view, 300, 190), BACKGROUND, "below the ground");
    assert_eq!(at(&px, &view, 200, 174), BACKGROUND, "left of x = 0");
    // Grid lines every 5 voxels of the world, behind the voxels: x = 0 is
    // column 216, y = 0.5 row 119; y = 0 (row 179) is under the ground.
    assert_eq!(at(&px, &view, 216, 100), GRID, "the line x = 0");
    assert_eq!(
        at(&px, &view, 276, 119),
        GRID,
        "the lines x = 0.5 and y = 0.5"
    );
    assert_eq!(
        at(&px, &view, 400, 179),
        f,
        "the line y = 0 behind the ground"
    );
    assert_eq!(at(&px, &view, 215, 100), BACKGROUND);
    let colours: std::collections::BTreeSet<u8> = px.iter().copied().collect();
    assert_eq!(
        colours,
        [BACKGROUND, r, s, h, v, f, GRID].into_iter().collect()
    );
}

#[test]
fn the_camera_follows_the_robot_as_it_moves() {
    let (mut sim, robot) = walker_sim();
    let view = View::default();
    let (mut before, mut after) = (Vec::new(), Vec::new());
    draw_frame(&sim, robot, &view, &mut before).unwrap();
    for _ in 0..30 {
        sim.set_action(robot, &[1.6, 0.6]).unwrap();
        sim.step();
    }
    draw_frame(&sim, robot, &view, &mut after).unwrap();
    assert_ne!(before, after, "the body deformed");
    // Still centred: the middle column crosses the robot in both frames.
    let robot_colours = [3, 4, 1, 2].map(|c| palette_index(Material::from_code(c).unwrap()));
    let middle = |px: &[u8]| (0..240).any(|y| robot_colours.contains(&at(px, &view, 240, y)));
    assert!(middle(&before) && middle(&after));
}

#[test]
fn a_gif_holds_every_frame_with_its_caption_in_the_fixed_palette_and_is_the_same_bytes_twice() {
    let record = |captions: bool| {
        let (mut sim, robot) = walker_sim();
        let view = View {
            cell_px: 4,
            width_cells: 30,
            height_cells: 10,
        };
        let mut gif = EpisodeGif::new(view, 3, 1).unwrap();
        if !captions {
            gif = gif.without_captions();
        }
        let mut frames = Vec::new();
        for step in 0..5 {
            let caption = episode_caption("Walker-v0", step, 0.25 * step as f64);
            let mut px = Vec::new();
            draw_frame(&sim, robot, &view, &mut px).unwrap();
            if captions {
                draw_caption(&caption, caption_scale(view.cell_px), 120, 40, &mut px);
            }
            frames.push(px);
            gif.record(&sim, robot, &caption).unwrap();
            sim.set_action(robot, &[0.6, 1.6]).unwrap();
            sim.step();
        }
        assert_eq!(gif.frames(), 5);
        let (bytes, n) = gif.finish().unwrap();
        assert_eq!(n, 5);
        (bytes, frames)
    };
    let decode = |bytes: &[u8]| {
        let mut options = gif::DecodeOptions::new();
        options.set_color_output(gif::ColorOutput::Indexed);
        let mut decoder = options.read_info(bytes).unwrap();
        assert_eq!((decoder.width(), decoder.height()), (120, 40));
        assert_eq!(decoder.global_palette().unwrap(), palette().as_slice());
        let mut decoded = Vec::new();
        while let Some(frame) = decoder.read_next_frame().unwrap() {
            assert_eq!(frame.delay, 3);
            assert_eq!((frame.width, frame.height), (120, 40));
            decoded.push(frame.buffer.to_vec());
        }
        decoded
    };
    let (bytes, drawn) = record(true);
    assert_eq!(record(true).0, bytes, "same episode, same bytes");
    assert_eq!(&bytes[..6], b"GIF89a");
    let decoded = decode(&bytes);
    assert_eq!(decoded, drawn);
    assert!(decoded[0].contains(&TEXT), "the caption is drawn");
    assert_eq!(
        episode_caption("Walker-v0", 3, 0.75),
        "Walker-v0  step 3  return 0.75"
    );

    let (plain, drawn) = record(false);
    let decoded = decode(&plain);
    assert_eq!(decoded, drawn);
    assert!(!decoded[0].contains(&TEXT), "no caption without captions");
}

#[test]
fn a_view_or_object_that_cannot_be_drawn_is_refused_by_name() {
    let (sim, robot) = walker_sim();
    let mut px = Vec::new();
    let bad = |view: View| EpisodeGif::new(view, 2, 1).err().unwrap();
    let zero = View {
        cell_px: 0,
        ..View::default()
    };
    assert!(matches!(bad(zero), RenderError::ZeroCellSize));
    let empty = View {
        width_cells: 0,
        ..View::default()
    };
    let e = bad(empty);
    assert!(e.to_string().contains("0x20"), "{e}");
    let huge = View {
        cell_px: 1000,
        ..View::default()
    };
    let e = bad(huge);
    assert!(e.to_string().contains("40000x20000"), "{e}");
    let e = draw_frame(&sim, robot + 7, &View::default(), &mut px).unwrap_err();
    assert!(
        e.to_string()
            .contains("object 7 does not exist (the simulator has 2)"),
        "{e}"
    );
    let e = EpisodeGif::new(View::default(), 2, 1)
        .unwrap()
        .finish()
        .unwrap_err();
    assert!(matches!(e, RenderError::NoFrames), "{e}");
}

#[test]
fn every_nth_state_and_the_last_become_frames() {
    let count = |states: usize, every: u32| {
        let (mut sim, robot) = walker_sim();
        let mut gif = EpisodeGif::new(View::default(), 2, every).unwrap();
        let mut last = Vec::new();
        for _ in 0..states {
            gif.record(&sim, robot, "").unwrap();
            draw_frame(&sim, robot, &View::default(), &mut last).unwrap();
            sim.set_action(robot, &[1.6, 0.6]).unwrap();
            sim.step();
        }
        let (bytes, frames) = gif.finish().unwrap();
        let mut options = gif::DecodeOptions::new();
        options.set_color_output(gif::ColorOutput::Indexed);
        let mut decoder = options.read_info(bytes.as_slice()).unwrap();
        let mut decoded = Vec::new();
        while let Some(frame) = decoder.read_next_frame().unwrap() {
            decoded.push(frame.buffer.to_vec());
        }
        assert_eq!(decoded.len(), frames);
        assert_eq!(
            decoded.last(),
            Some(&last),
            "the last state is the last frame"
        );
        frames
    };
    assert_eq!(count(7, 3), 3, "states 0, 3 and 6");
    assert_eq!(count(8, 3), 4, "states 0, 3, 6 and the last, 7");
    assert_eq!(count(1, 5), 1);
    assert_eq!(count(4, 0), 4, "0 is read as every state");
}

#[test]
fn actuators_are_drawn_darker_while_contracted_and_lighter_while_expanded() {
    use preco_render::episode::actuation_shade;
    let (mut sim, robot) = walker_sim();
    // The horizontal actuator (voxel 0) driven to contract, the vertical one
    // (voxel 1) to expand; rigid and soft voxels have no level. They share
    // no driven edge, so each level is its own action.
    assert_eq!(
        sim.actuation_level(robot, 0),
        Some(1.0),
        "before any action"
    );
    for _ in 0..3 {
        sim.set_action(robot, &[0.6, 1.6]).unwrap();
        sim.step();
    }
    let h_level = sim.actuation_level(robot, 0).unwrap();
    let v_level = sim.actuation_level(robot, 1).unwrap();
    assert!(
        (h_level - 0.6).abs() < 1e-12 && (v_level - 1.6).abs() < 1e-12,
        "{h_level} {v_level}"
    );
    assert_eq!(sim.actuation_level(robot, 2), None, "rigid");
    assert_eq!(sim.actuation_level(robot, 9), None, "no such voxel");
    let h = Material::HorizontalActuator;
    let v = Material::VerticalActuator;
    let (h_shade, v_shade) = (actuation_shade(h, h_level), actuation_shade(v, v_level));
    let shades: std::collections::BTreeSet<u8> = [0.6, 0.8, 1.0, 1.2, 1.6]
        .iter()
        .flat_map(|&l| [actuation_shade(h, l), actuation_shade(v, l)])
        .collect();
    assert_eq!(shades.len(), 10, "five distinct shades per actuator");
    assert_eq!(actuation_shade(h, 1.05), palette_index(h), "near neutral");
    assert_eq!(actuation_shade(h, f64::NAN), palette_index(h));
    assert_eq!(
        actuation_shade(Material::Soft, 0.6),
        palette_index(Material::Soft)
    );
    // Darker and lighter than the material's colour, in the GIF's palette.
    let p = palette();
    let brightness = |i: u8| -> u32 {
        p[3 * i as usize..3 * i as usize + 3]
            .iter()
            .map(|&c| u32::from(c))
            .sum()
    };
    assert!(brightness(h_shade) < brightness(palette_index(h)));
    assert!(brightness(v_shade) > brightness(palette_index(v)));
    assert!(usize::from(h_shade.max(v_shade)) < p.len() / 3);
    // The frame draws the actuators in those shades, not their plain
    // colours, and the rigid and soft voxels in theirs.
    let view = View::default();
    let mut px = Vec::new();
    draw_frame(&sim, robot, &view, &mut px).unwrap();
    let colours: std::collections::BTreeSet<u8> = px.iter().copied().collect();
    assert!(
        colours.contains(&h_shade) && colours.contains(&v_shade),
        "{colours:?}"
    );
    assert!(!colours.contains(&palette_index(h)) && !colours.contains(&palette_index(v)));
    assert!(colours.contains(&palette_index(Material::Rigid)));
    assert!(colours.contains(&palette_index(Material::Soft)));
}

#[test]
fn a_growing_design_comes_first_one_held_frame_per_canvas_with_a_voxel() {
    use preco_render::episode::{draw_design, DESIGN_DELAY_CS};
    let view = View::default();
    let cell = view.cell_px as usize;
    let (w, h) = view.size_px().unwrap();
    let (w, h) = (usize::from(w), usize::from(h));
    // The canvas is centred across the frame, its bottom row on the
    // follow line; a cell has a grid border and its material inside.
    let mut canvas = Body::empty(3, 3);
    canvas.set(1, 1, Material::Rigid);
    canvas.set(2, 0, Material::VerticalActuator);
    let mut pixels = Vec::new();
    draw_design(&canvas, &view, &mut pixels).unwrap();
    let left = (w - 3 * cell) / 2;
    let bottom = h - (h as f64 * View::FOLLOW_HEIGHT).round() as usize;
    let top = bottom - 3 * cell;
    let centre =
        |r: usize, c: usize| pixels[(top + r * cell + cell / 2) * w + left + c * cell + cell / 2];
    assert_eq!(centre(1, 1), palette_index(Material::Rigid));
    assert_eq!(centre(2, 0), palette_index(Material::VerticalActuator));
    assert_eq!(centre(0, 0), BACKGROUND, "an empty cell");
    assert_eq!(pixels[top * w + left], GRID, "a cell's border");
    assert_eq!(pixels[(top - 1) * w + left], BACKGROUND, "above the canvas");

    // An empty canvas is no frame; each other is one, held longer than the
    // episode's, and the episode's states follow at their own delay.
    let (sim, robot) = walker_sim();
    let mut gif = EpisodeGif::new(view, 2, 1).unwrap();
    gif.record_design(&Body::empty(3, 3), "design 0/2").unwrap();
    gif.record_design(&canvas, "design 1/2").unwrap();
    gif.record(&sim, robot, "step 0").unwrap();
    assert!(matches!(
        gif.record_design(&canvas, "late"),
        Err(RenderError::DesignAfterEpisode)
    ));
    let (bytes, frames) = gif.finish().unwrap();
    assert_eq!(frames, 2);
    let mut options = gif::DecodeOptions::new();
    options.set_color_output(gif::ColorOutput::Indexed);
    let mut decoder = options.read_info(bytes.as_slice()).unwrap();
    let mut delays = Vec::new();
    while let Some(frame) = decoder.read_next_frame().unwrap() {
        delays.push(frame.delay);
    }
    assert_eq!(delays, [DESIGN_DELAY_CS, 2]);
}
