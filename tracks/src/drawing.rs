//! Pictures for people: the HUD drawn onto a frame (speed and race time, in the bottom strip
//! the lidar never reads) and the top-down map of a track with a driven line.

use crate::render::Raster;
use crate::track::Track;

/// 3×5 glyphs of the digits, `.` and `:`, one row of 3 bits per line (MSB left).
const GLYPHS: [(char, [u8; 5]); 12] = [
    ('0', [7, 5, 5, 5, 7]),
    ('1', [2, 6, 2, 2, 7]),
    ('2', [7, 1, 7, 4, 7]),
    ('3', [7, 1, 7, 1, 7]),
    ('4', [5, 5, 7, 1, 1]),
    ('5', [7, 4, 7, 1, 7]),
    ('6', [7, 4, 7, 5, 7]),
    ('7', [7, 1, 2, 2, 2]),
    ('8', [7, 5, 7, 5, 7]),
    ('9', [7, 5, 7, 1, 7]),
    ('.', [0, 0, 0, 0, 2]),
    (':', [0, 2, 0, 2, 0]),
];

/// First row of the HUD strip: below the lidar's origin row (44/49 of the height, docs/architecture.md
/// §5), which no beam reads.
pub fn hud_top(height: usize) -> usize {
    height * 44 / 49 + 2
}

/// Writes `text` (digits, `.`, `:`) into an RGBA frame with its top-left corner at
/// (`row`, `column`), each glyph pixel a `scale`×`scale` square.
pub fn draw_text(
    rgba: &mut [u8],
    width: usize,
    (row, column): (usize, usize),
    scale: usize,
    text: &str,
    colour: [u8; 4],
) {
    let height = rgba.len() / (4 * width);
    for (k, character) in text.chars().enumerate() {
        let Some((_, glyph)) = GLYPHS.iter().find(|(c, _)| *c == character) else {
            continue;
        };
        let left = column + k * 4 * scale;
        for (glyph_row, bits) in glyph.iter().enumerate() {
            for glyph_column in 0..3 {
                if bits >> (2 - glyph_column) & 1 == 0 {
                    continue;
                }
                for dy in 0..scale {
                    for dx in 0..scale {
                        let (y, x) = (
                            row + glyph_row * scale + dy,
                            left + glyph_column * scale + dx,
                        );
                        if y < height && x < width {
                            rgba[4 * (y * width + x)..4 * (y * width + x) + 4]
                                .copy_from_slice(&colour);
                        }
                    }
                }
            }
        }
    }
}

/// The HUD: speed (km/h) at the bottom left, race time at the bottom right, in white.
pub fn draw_hud(rgba: &mut [u8], width: usize, speed_kmh: f64, race_time: f64) {
    let height = rgba.len() / (4 * width);
    let top = hud_top(height);
    let scale = ((height - top) / 7).max(1);
    let white = [240, 240, 240, 255];
    draw_text(
        rgba,
        width,
        (top + scale, 2 * scale),
        scale,
        &format!("{:.0}", speed_kmh.abs()),
        white,
    );
    let minutes = (race_time / 60.0).floor();
    let time = format!("{minutes:.0}:{:05.2}", race_time - 60.0 * minutes);
    let right = width.saturating_sub((time.len() * 4 + 2) * scale);
    draw_text(rgba, width, (top + scale, right), scale, &time, white);
}

/// A top-down map of `track`, `width` pixels wide (height to fit), with `line` (world points)
/// drawn over it in red: packed RGBA rows, and the height.
pub fn draw_map(
    track: &Track,
    raster: &Raster,
    line: &[[f64; 2]],
    width: usize,
) -> (Vec<u8>, usize) {
    let margin = track.half_width + track.border + 10.0;
    let [x0, y0, x1, y1] = track.bounds();
    let (x0, y0, x1, y1) = (x0 - margin, y0 - margin, x1 + margin, y1 + margin);
    let metres_per_pixel = (x1 - x0) / width as f64;
    let height = ((y1 - y0) / metres_per_pixel).ceil() as usize;
    let to_world = |row: usize, column: usize| {
        [
            x0 + (column as f64 + 0.5) * metres_per_pixel,
            y1 - (row as f64 + 0.5) * metres_per_pixel,
        ]
    };
    let mut rgba = vec![0; 4 * width * height];
    for row in 0..height {
        for column in 0..width {
            let distance = raster
                .distance(to_world(row, column))
                .unwrap_or(f64::INFINITY);
            let colour = if distance < track.half_width {
                [118, 118, 122, 255]
            } else if distance < track.half_width + track.border {
                [14, 14, 16, 255]
            } else {
                [74, 128, 62, 255]
            };
            rgba[4 * (row * width + column)..4 * (row * width + column) + 4]
                .copy_from_slice(&colour);
        }
    }
    let mut dot = |[x, y]: [f64; 2], radius: isize, colour: [u8; 4]| {
        let column = ((x - x0) / metres_per_pixel) as isize;
        let row = ((y1 - y) / metres_per_pixel) as isize;
        for dy in -radius..=radius {
            for dx in -radius..=radius {
                let (r, c) = (row + dy, column + dx);
                if r >= 0 && c >= 0 && (r as usize) < height && (c as usize) < width {
                    let at = 4 * (r as usize * width + c as usize);
                    rgba[at..at + 4].copy_from_slice(&colour);
                }
            }
        }
    };
    let step = metres_per_pixel / 2.0;
    for pair in line.windows(2) {
        let [a, b] = [pair[0], pair[1]];
        let length = (b[0] - a[0]).hypot(b[1] - a[1]);
        let n = (length / step).ceil().max(1.0) as usize;
        for k in 0..=n {
            let t = k as f64 / n as f64;
            dot(
                [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])],
                1,
                [220, 30, 30, 255],
            );
        }
    }
    let finish = track.at(track.start_s() + track.race_length).0;
    dot(track.points[track.start_index], 4, [255, 255, 255, 255]);
    dot(finish, 4, [255, 210, 0, 255]);
    (rgba, height)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hud_stays_below_the_lidar_origin() {
        let (width, height) = (958, 488);
        let mut frame = vec![0; 4 * width * height];
        draw_hud(&mut frame, width, 187.0, 83.25);
        let lit_rows: Vec<usize> = (0..height)
            .filter(|row| {
                frame[4 * row * width..4 * (row + 1) * width]
                    .iter()
                    .any(|&b| b != 0)
            })
            .collect();
        assert!(!lit_rows.is_empty());
        assert!(
            lit_rows.iter().all(|&row| row > height * 44 / 49),
            "{lit_rows:?}"
        );
    }

    #[test]
    fn map_shows_road_and_line() {
        let track = crate::catalogue::find("oval").unwrap();
        let raster = Raster::new(&track);
        let line = [[0.0, 0.0], [100.0, 0.0]];
        let (rgba, height) = draw_map(&track, &raster, &line, 300);
        assert_eq!(rgba.len(), 4 * 300 * height);
        let red = rgba
            .chunks_exact(4)
            .filter(|p| *p == [220, 30, 30, 255])
            .count();
        let grey = rgba
            .chunks_exact(4)
            .filter(|p| *p == [118, 118, 122, 255])
            .count();
        assert!(red > 50 && grey > 1000, "red {red}, grey {grey}");
    }
}
