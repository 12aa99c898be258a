//! What the agent sees, as pictures: the lidar's beams drawn on its frame, the frame stack
//! laid out side by side.

use crate::{FrameStack, Lidar};

const BEAM: [u8; 4] = [40, 120, 255, 255];
const HIT: [u8; 4] = [255, 40, 40, 255];

fn put(
    rgba: &mut [u8],
    width: usize,
    height: usize,
    (row, column): (isize, isize),
    colour: [u8; 4],
) {
    if row >= 0 && column >= 0 && (row as usize) < height && (column as usize) < width {
        let at = 4 * (row as usize * width + column as usize);
        rgba[at..at + 4].copy_from_slice(&colour);
    }
}

/// Draws each beam from the origin to where it stopped (blue, 3 px wide) and the stop point
/// (a red square) onto a packed RGBA frame.
pub fn draw_lidar(rgba: &mut [u8], width: usize, height: usize, lidar: &Lidar, scan: &[f32]) {
    let (origin_row, origin_column) = lidar.origin();
    for (beam, &distance) in scan.iter().enumerate() {
        let (end_row, end_column) = lidar.point(beam, distance);
        let (dr, dc) = (
            end_row as f64 - origin_row as f64,
            end_column as f64 - origin_column as f64,
        );
        let steps = dr.abs().max(dc.abs()).ceil().max(1.0) as usize;
        for k in 0..=steps {
            let t = k as f64 / steps as f64;
            let row = (origin_row as f64 + t * dr).round() as isize;
            let column = (origin_column as f64 + t * dc).round() as isize;
            for (a, b) in [(0, 0), (0, 1), (1, 0), (0, -1), (-1, 0)] {
                put(rgba, width, height, (row + a, column + b), BEAM);
            }
        }
        for a in -3..=3 {
            for b in -3..=3 {
                put(
                    rgba,
                    width,
                    height,
                    (end_row as isize + a, end_column as isize + b),
                    HIT,
                );
            }
        }
    }
}

/// The stack's images oldest first, left to right, each scaled up `scale` times, with a
/// 2-pixel white gap: packed RGBA, and the picture's width and height.
pub fn stack_picture(stack: &FrameStack, scale: usize) -> (Vec<u8>, usize, usize) {
    let side = stack.side() * scale;
    let gap = 2;
    let width = stack.depth() * side + (stack.depth() - 1) * gap;
    let mut rgba = vec![255; 4 * width * side];
    for (k, image) in stack.images().enumerate() {
        let left = k * (side + gap);
        for row in 0..side {
            for column in 0..side {
                let v = image[(row / scale) * stack.side() + column / scale];
                let at = 4 * (row * width + left + column);
                rgba[at..at + 4].copy_from_slice(&[v, v, v, 255]);
            }
        }
    }
    (rgba, width, side)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Frame, LidarConfig};

    #[test]
    fn beams_are_drawn_from_the_origin_to_their_stop() {
        let (width, height) = (200, 100);
        let lidar = Lidar::new(LidarConfig::default(), width, height).unwrap();
        let scan: Vec<f32> = (0..19).map(|_| 30.0).collect();
        let mut rgba = vec![0; 4 * width * height];
        draw_lidar(&mut rgba, width, height, &lidar, &scan);
        let (row, column) = lidar.origin();
        assert_eq!(&rgba[4 * (row * width + column)..][..4], BEAM);
        let (end_row, end_column) = lidar.point(9, 30.0);
        assert_eq!(&rgba[4 * (end_row * width + end_column)..][..4], HIT);
    }

    #[test]
    fn stack_picture_lays_images_out_oldest_first() {
        let frame =
            |v: u8| Frame::from_rgba(8, 8, vec![v; 256], std::time::Instant::now()).unwrap();
        let mut stack = FrameStack::new(8, 8, 4, 2);
        stack.reset(&frame(10));
        stack.push(&frame(200));
        let (rgba, width, height) = stack_picture(&stack, 2);
        assert_eq!((width, height), (2 * 8 + 2, 8));
        assert_eq!(rgba[0], 10);
        assert_eq!(rgba[4 * (width - 1)], 200);
        assert_eq!(rgba[4 * 8], 255, "white gap");
    }
}
