//! The observation pipeline on the synthetic world: the lidar against the renderer's own
//! ground truth.

use std::sync::Arc;

use capture::{Lidar, LidarConfig, Pixels};
use tracks::render::Renderer;
use tracks::{Autopilot, CarParams, Track, World};

/// The lidar's distance on each beam if it stopped at the first pixel whose exact ground
/// point is past the road edge (or the frame's edge).
fn true_scan(lidar: &Lidar, view: &tracks::render::View<'_>, track: &Track) -> Vec<f32> {
    (0..lidar.beam_count())
        .map(|beam| {
            let pixels: Vec<_> = lidar.beam_pixels(beam).collect();
            let stop = pixels.iter().position(|&(row, column)| {
                view.shows_past_road_edge(track, row, column) == Some(true)
            });
            lidar.distance_of(stop.unwrap_or(pixels.len()))
        })
        .collect()
}

#[test]
fn lidar_matches_the_renderers_ground_truth_within_a_pixel_on_200_frames() {
    let mut frames = 0;
    for name in ["technical", "oval"] {
        let track = Arc::new(tracks::find(name).unwrap());
        let renderer = Renderer::standard(&track, 958, 488);
        let lidar = Lidar::new(LidarConfig::default(), 958, 488).unwrap();
        let mut world = World::new(track.clone(), CarParams::default());
        let pilot = Autopilot::new(&world);
        let mut frame = vec![0; 4 * 958 * 488];
        let mut scan = vec![0.0; 19];
        while world.finish_time().is_none() && frames < 220 {
            for _ in 0..5 {
                world.advance(pilot.act(&world), 0.05);
            }
            renderer.render(world.pose(), &mut frame);
            lidar.scan_rgba(&frame, 958, 488, &mut scan).unwrap();
            let view = renderer.view(world.pose());
            assert_eq!((view.width(), view.height()), (958, 488));
            let truth = true_scan(&lidar, &view, &track);
            for (beam, (seen, true_distance)) in scan.iter().zip(&truth).enumerate() {
                assert!(
                    (seen - true_distance).abs() <= 1.0,
                    "{name} t={:.2}s beam {beam}: lidar {seen}, truth {true_distance} ({scan:?} vs {truth:?})",
                    world.time()
                );
            }
            let mut sparse = vec![0.0; 19];
            lidar.scan(&view, &mut sparse).unwrap();
            assert_eq!(sparse, scan, "the sparse path reads the same pixels");
            frames += 1;
        }
    }
    assert!(frames >= 200, "{frames} frames");
}

/// The committed sequence (captured from the `rtrl sim` window) through the pipeline gives the
/// stored lidar of every frame and the stored stack after the last.
#[test]
fn committed_sequence_gives_the_stored_lidar_and_stack() {
    use capture::{Frame, FrameSource, FrameStack, Sequence};
    let data = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data");
    let expected: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(data.join("sim-classic-expected.json")).unwrap(),
    )
    .unwrap();
    let sequence = Sequence::open(&data.join("sim-classic")).unwrap();
    assert_eq!(sequence.len(), 6);
    let lidar = Lidar::new(LidarConfig::default(), 958, 488).unwrap();
    let mut stack = FrameStack::new(958, 488, 64, 4);
    let mut source = sequence.into_source();
    let mut scan = vec![0.0f32; 19];
    let mut index = 0;
    while let Some(frame) = source.next_frame().unwrap() {
        lidar.scan_rgba(frame.rgba(), 958, 488, &mut scan).unwrap();
        let stored: Vec<f32> = serde_json::from_value(expected["lidar"][index].clone()).unwrap();
        assert_eq!(scan, stored, "frame {index}");
        if index == 0 {
            stack.reset(&frame);
        } else {
            stack.push(&frame);
        }
        index += 1;
    }
    let picture = Frame::load_png(&data.join("sim-classic-stack.png")).unwrap();
    let (rgba, width, height) = capture::agent_view::stack_picture(&stack, 1);
    assert_eq!(
        (width as u32, height as u32),
        (picture.width(), picture.height())
    );
    assert!(
        rgba == picture.rgba(),
        "the stack differs from sim-classic-stack.png"
    );
}
