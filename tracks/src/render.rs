//! The driver's view: the ground plane in perspective from the driver's seat (car hidden),
//! sky above the horizon, a grey road with light texture between black borders, green
//! off-road, painted start and finish lines. Plus the top-down map for pictures.
//!
//! Every pixel is one function of its row and column ([`View::pixel`]), so the full frame
//! ([`Renderer::render`]) and the sparse path that shades only the pixels a caller asks for
//! (what a lidar reads) give the same values bit for bit.

use std::sync::Arc;

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::track::Track;

/// Side of one raster cell, metres.
const CELL: f32 = 0.5;
/// Raster distances are stored in 1/256 m (up to 256 m).
const UNITS_PER_METRE: f32 = 256.0;
/// Segments either side of a cell's nearest one that an exact distance looks at.
const EXACT_WINDOW: isize = 4;
/// Bilinear distances closer than this to a limit are checked exactly, in raster units (5 cm,
/// well above the bilinear error of a few millimetres on the tightest turn).
const EXACT_BAND: f32 = 0.05 * UNITS_PER_METRE;
/// Widening of the coarse raster's ranges, in its 1/4 m units.
const BLOCK_SLACK: f32 = 0.1;
/// Side of a block of the coarse min/max raster, cells.
const BLOCK: usize = 4;
/// Raster units (1/256 m) per unit of the coarse raster (1/4 m).
const UNITS_PER_BLOCK_UNIT: f32 = UNITS_PER_METRE / 4.0;

/// A distance limit in raster units as the coarse raster's threshold: `ceil(limit / 8)`.
fn block_limit(limit: f64) -> u8 {
    // Through f32 as the fine comparison sees the limit; u8::MAX never passes a `<` test.
    (limit as f32 / UNITS_PER_BLOCK_UNIT)
        .ceil()
        .clamp(0.0, 254.0) as u8
}

#[derive(Clone, Copy)]
enum Material {
    Road,
    Border,
    OffRoad,
}
/// How far past the border the raster keeps exact distances, metres.
const MARGIN: f64 = 14.0;
/// Widest border widening at a distance, metres: inside the raster's exact margin.
const MAX_WIDENING: f64 = MARGIN - 1.0;
/// Half-length of a painted line along the track, metres; size of its checker squares.
const PAINT_HALF_LENGTH: f32 = 1.0;
const CHECKER: f32 = 2.0;

/// Distance from the centreline on a grid over the track, for fast lookups by the renderer.
#[derive(Clone, Debug)]
pub struct Raster {
    origin: [f64; 2],
    columns: usize,
    rows: usize,
    /// Distance to the centreline in 1/256 m, row-major; `u16::MAX` far from the track.
    distance: Vec<u16>,
    /// Per block of BLOCK×BLOCK cells: the least and greatest distance of its cells and of the
    /// next row and column (all a bilinear lookup in the block touches), in 1/4 m, rounded
    /// outwards. Small enough to stay in cache; settles most pixels without `distance`.
    blocks: Vec<[u8; 2]>,
    block_columns: usize,
    /// Nearest centreline segment of each cell, for exact distances near the road edges.
    nearest: Vec<u32>,
    /// The centreline (a copy of the track's), and whether it is a loop.
    points: Vec<[f64; 2]>,
    closed: bool,
}

impl Raster {
    pub fn new(track: &Track) -> Self {
        let reach = track.half_width + track.border + MARGIN;
        let [x0, y0, x1, y1] = track.bounds();
        let origin = [x0 - reach - 1.0, y0 - reach - 1.0];
        let cell = f64::from(CELL);
        let columns = ((x1 - x0 + 2.0 * reach + 2.0) / cell).ceil() as usize + 2;
        let rows = ((y1 - y0 + 2.0 * reach + 2.0) / cell).ceil() as usize + 2;
        let mut distance = vec![u16::MAX; columns * rows];
        let mut nearest = vec![0u32; columns * rows];
        // Every segment of the centreline, the same 0.5 m chords the physics uses.
        let count = track.segment_count();
        for start in 0..count {
            let a = track.points[start];
            let b = track.points[(start + 1) % track.points.len()];
            let low = |u: f64, o: f64| (((u - reach - o) / cell).floor().max(0.0)) as usize;
            let (c0, r0) = (
                low(a[0].min(b[0]), origin[0]),
                low(a[1].min(b[1]), origin[1]),
            );
            let c1 =
                (((a[0].max(b[0]) + reach - origin[0]) / cell).ceil() as usize).min(columns - 1);
            let r1 = (((a[1].max(b[1]) + reach - origin[1]) / cell).ceil() as usize).min(rows - 1);
            let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
            let length2 = (dx * dx + dy * dy).max(1e-12);
            for row in r0..=r1 {
                let py = origin[1] + row as f64 * cell;
                for column in c0..=c1 {
                    let px = origin[0] + column as f64 * cell;
                    let t = (((px - a[0]) * dx + (py - a[1]) * dy) / length2).clamp(0.0, 1.0);
                    let d = (px - a[0] - t * dx).hypot(py - a[1] - t * dy);
                    let code = (d * f64::from(UNITS_PER_METRE)).round().min(65534.0) as u16;
                    let at = row * columns + column;
                    if code < distance[at] {
                        distance[at] = code;
                        nearest[at] = start as u32;
                    }
                }
            }
        }
        let (block_columns, block_rows) = (columns.div_ceil(BLOCK), rows.div_ceil(BLOCK));
        let mut blocks = vec![[u8::MAX, 0]; block_columns * block_rows];
        for row in 0..rows {
            for column in 0..columns {
                // In 1/4 m, widened by BLOCK_SLACK: the exact distance inside a cell can pass
                // its corners by a few millimetres where the road curves.
                let d = f32::from(distance[row * columns + column]) / UNITS_PER_METRE * 4.0;
                let (low, high) = (
                    (d - BLOCK_SLACK).floor().clamp(0.0, 255.0) as u8,
                    (d + BLOCK_SLACK).ceil().min(255.0) as u8,
                );
                // This cell is a corner of the lookups of its own block and of the blocks
                // holding the cell above or to the left.
                for block_row in [row / BLOCK, row.saturating_sub(1) / BLOCK] {
                    for block_column in [column / BLOCK, column.saturating_sub(1) / BLOCK] {
                        let block = &mut blocks[block_row * block_columns + block_column];
                        *block = [block[0].min(low), block[1].max(high)];
                    }
                }
            }
        }
        Self {
            origin,
            columns,
            rows,
            distance,
            blocks,
            block_columns,
            nearest,
            points: track.points.clone(),
            closed: track.closed,
        }
    }

    /// Exact distance, in raster units, from a point (metres) to the centreline segments
    /// around the nearest segment of cell (`ix`, `iy`).
    fn exact_distance(&self, ix: usize, iy: usize, [x, y]: [f64; 2]) -> f32 {
        let count = if self.closed {
            self.points.len()
        } else {
            self.points.len() - 1
        };
        let centre = self.nearest[iy * self.columns + ix] as isize;
        let mut best_squared = f64::INFINITY;
        for offset in -EXACT_WINDOW..=EXACT_WINDOW {
            let index = centre + offset;
            let index = if self.closed {
                index.rem_euclid(count as isize) as usize
            } else if index < 0 || index >= count as isize {
                continue;
            } else {
                index as usize
            };
            let a = self.points[index];
            let b = self.points[(index + 1) % self.points.len()];
            let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
            let t = (((x - a[0]) * dx + (y - a[1]) * dy) / (dx * dx + dy * dy).max(1e-12))
                .clamp(0.0, 1.0);
            let (ex, ey) = (x - a[0] - t * dx, y - a[1] - t * dy);
            best_squared = best_squared.min(ex * ex + ey * ey);
        }
        (best_squared.sqrt() * f64::from(UNITS_PER_METRE)) as f32
    }

    /// Bilinear distance to the centreline at a point in raster cells, in 1/256 m; `None` off
    /// the raster.
    #[inline(always)]
    fn distance_at(&self, gx: f32, gy: f32) -> Option<f32> {
        let (ix, iy, fx, fy) = self.cell(gx, gy)?;
        Some(self.bilinear(iy * self.columns + ix, fx, fy))
    }

    /// Column and row of the cell holding a point, and the point's position inside it.
    #[inline(always)]
    fn cell(&self, gx: f32, gy: f32) -> Option<(usize, usize, f32, f32)> {
        if !(gx >= 0.0 && gy >= 0.0) {
            return None;
        }
        let (ix, iy) = (gx as usize, gy as usize);
        if ix + 1 >= self.columns || iy + 1 >= self.rows {
            return None;
        }
        Some((ix, iy, gx - ix as f32, gy - iy as f32))
    }

    #[inline(always)]
    fn bilinear(&self, i: usize, fx: f32, fy: f32) -> f32 {
        let d = &self.distance;
        let top = f32::from(d[i]) + fx * (f32::from(d[i + 1]) - f32::from(d[i]));
        let below = i + self.columns;
        let bottom = f32::from(d[below]) + fx * (f32::from(d[below + 1]) - f32::from(d[below]));
        top + fy * (bottom - top)
    }

    /// Distance to the centreline at a world point, metres (`None` off the raster).
    pub fn distance(&self, point: [f64; 2]) -> Option<f64> {
        let (gx, gy) = self.to_grid(point);
        self.distance_at(gx, gy)
            .map(|units| f64::from(units / UNITS_PER_METRE))
    }

    fn to_grid(&self, [x, y]: [f64; 2]) -> (f32, f32) {
        (
            ((x - self.origin[0]) / f64::from(CELL)) as f32,
            ((y - self.origin[1]) / f64::from(CELL)) as f32,
        )
    }
}

/// Where the eye is and how it sees.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Camera {
    /// Eye height above the road, metres.
    pub height: f64,
    /// Horizontal field of view, degrees.
    pub fov_degrees: f64,
    /// Row of the horizon as a share of the image height from the top.
    pub horizon: f64,
    /// Ground further than this is drawn as distant off-road, metres.
    pub draw_distance: f64,
}

impl Default for Camera {
    fn default() -> Self {
        Self {
            height: 1.6,
            fov_degrees: 100.0,
            horizon: 0.42,
            draw_distance: 400.0,
        }
    }
}

/// Colour and brightness of the world (vary it for robust policies).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Appearance {
    /// Multiplies every colour (0.85–1.15 when varied).
    pub brightness: f32,
    /// Per-channel factor on top of the brightness (±6 % when varied).
    pub tint: [f32; 3],
}

impl Default for Appearance {
    fn default() -> Self {
        Self {
            brightness: 1.0,
            tint: [1.0; 3],
        }
    }
}

impl Appearance {
    /// A seeded variation; borders stay black (below 55 on every channel) and nothing else
    /// becomes black.
    pub fn varied(seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        Self {
            brightness: rng.random_range(0.85..1.15),
            tint: std::array::from_fn(|_| rng.random_range(0.94..1.06)),
        }
    }
}

const SHADES: usize = 8;

#[derive(Clone, Debug)]
struct Palette {
    road: [[u8; 4]; SHADES],
    border: [[u8; 4]; SHADES],
    off_road: [[u8; 4]; SHADES],
    paint: [[u8; 4]; 2],
    sky_top: [f32; 3],
    sky_horizon: [f32; 3],
}

impl Palette {
    fn new(look: Appearance) -> Self {
        let colour = |rgb: [f32; 3]| -> [u8; 4] {
            let c = |i: usize| {
                (rgb[i] * look.brightness * look.tint[i])
                    .round()
                    .clamp(0.0, 255.0) as u8
            };
            [c(0), c(1), c(2), 255]
        };
        let shaded = |base: [f32; 3], step: f32| -> [[u8; 4]; SHADES] {
            std::array::from_fn(|k| {
                let delta = (k as f32 - 3.5) * step;
                colour([base[0] + delta, base[1] + delta, base[2] + delta])
            })
        };
        let scale = |rgb: [f32; 3]| rgb.map(|v| v * look.brightness);
        Self {
            road: shaded([118.0, 118.0, 122.0], 1.5),
            border: shaded([14.0, 14.0, 16.0], 1.0),
            off_road: shaded([74.0, 128.0, 62.0], 3.0),
            paint: [colour([235.0, 235.0, 235.0]), colour([205.0, 40.0, 40.0])],
            sky_top: scale([92.0, 142.0, 214.0]),
            sky_horizon: scale([190.0, 214.0, 236.0]),
        }
    }
}

/// A painted line across the road: centre, unit tangent along the track, metres.
#[derive(Clone, Copy, Debug)]
struct Paint {
    centre: [f32; 2],
    tangent: [f32; 2],
}

/// Per-row constants of the perspective, fixed for an image size.
#[derive(Clone, Debug)]
struct RowGeometry {
    /// Ground distance ahead of the eye, in raster cells (`None` for sky rows).
    ahead: Option<f64>,
    /// Lateral raster cells per pixel column.
    lateral_per_column: f64,
    /// Road below this distance (1/256 m), border below `border_limit`.
    road_limit: f32,
    border_limit: f32,
    /// The same limits for the coarse raster's whole 1/4 m units: a unit value `v` is below
    /// a limit `L` exactly when `v < ceil(L / 8)`.
    road_block: u8,
    border_block: u8,
    /// Sky colour of the row (sky rows only).
    sky: [u8; 4],
}

/// Draws one track at one image size. Build once, render every frame.
#[derive(Clone, Debug)]
pub struct Renderer {
    raster: Arc<Raster>,
    width: usize,
    height: usize,
    rows: Vec<RowGeometry>,
    palette: Palette,
    paints: [Paint; 2],
    camera: Camera,
}

/// The car's pose as the renderer needs it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pose {
    pub position: [f64; 2],
    pub heading: f64,
}

impl Renderer {
    pub fn new(
        track: &Track,
        raster: Arc<Raster>,
        width: usize,
        height: usize,
        camera: Camera,
        look: Appearance,
    ) -> Self {
        let focal = (width as f64 / 2.0) / (camera.fov_degrees.to_radians() / 2.0).tan();
        let horizon_row = camera.horizon * height as f64;
        let palette = Palette::new(look);
        let units = f64::from(UNITS_PER_METRE);
        let road = track.half_width;
        let border = track.border;
        let rows = (0..height)
            .map(|row| {
                let below = row as f64 + 0.5 - horizon_row;
                let ahead = (below > 0.0).then(|| camera.height * focal / below);
                let sky_share = (row as f64 / horizon_row.max(1.0)).clamp(0.0, 1.0) as f32;
                let sky = std::array::from_fn(|i| {
                    if i == 3 {
                        255
                    } else {
                        let top = palette.sky_top[i];
                        (top + sky_share * (palette.sky_horizon[i] - top))
                            .round()
                            .clamp(0.0, 255.0) as u8
                    }
                });
                match ahead.filter(|&d| d <= camera.draw_distance) {
                    Some(d) => {
                        // Ground covered by one pixel, across and along the view; a lidar step
                        // moves at most one row and one column, up to √2 of that, so a border
                        // band 1.5 footprints wide is never stepped over.
                        let footprint = (d / focal).max(d * d / (camera.height * focal));
                        let widening = ((1.5 * footprint - border) / 2.0).clamp(0.0, MAX_WIDENING);
                        RowGeometry {
                            ahead: Some(d / f64::from(CELL)),
                            lateral_per_column: d / focal / f64::from(CELL),
                            road_limit: ((road - widening) * units) as f32,
                            border_limit: ((road + border + widening) * units) as f32,
                            road_block: block_limit((road - widening) * units),
                            border_block: block_limit((road + border + widening) * units),
                            sky,
                        }
                    }
                    None => RowGeometry {
                        ahead: None,
                        lateral_per_column: 0.0,
                        road_limit: 0.0,
                        border_limit: 0.0,
                        road_block: 0,
                        border_block: 0,
                        sky: if ahead.is_some() {
                            palette.off_road[3]
                        } else {
                            sky
                        },
                    },
                }
            })
            .collect();
        let paint_at = |s: f64| {
            let ([x, y], heading) = track.at(s);
            Paint {
                centre: [x as f32, y as f32],
                tangent: [heading.cos() as f32, heading.sin() as f32],
            }
        };
        let paints = [
            paint_at(track.start_s()),
            paint_at(track.start_s() + track.race_length),
        ];
        Self {
            raster,
            width,
            height,
            rows,
            palette,
            paints,
            camera,
        }
    }

    /// A renderer of `track` at `width`×`height` with its own raster, the default camera and
    /// the default look.
    pub fn standard(track: &Track, width: usize, height: usize) -> Self {
        let raster = Arc::new(Raster::new(track));
        Self::new(
            track,
            raster,
            width,
            height,
            Camera::default(),
            Appearance::default(),
        )
    }

    pub fn width(&self) -> usize {
        self.width
    }

    pub fn height(&self) -> usize {
        self.height
    }

    pub fn camera(&self) -> &Camera {
        &self.camera
    }

    /// The frame as seen from `pose`, for shading single pixels.
    pub fn view(&self, pose: Pose) -> View<'_> {
        let (sin, cos) = pose.heading.sin_cos();
        let (gx, gy) = self.raster.to_grid(pose.position);
        // Paint lines further than the draw distance cannot be on screen.
        let reach = (self.camera.draw_distance + 2.0 * f64::from(CHECKER)) as f32;
        let [x, y] = pose.position.map(|v| v as f32);
        let paints_in_view = self
            .paints
            .iter()
            .any(|paint| (paint.centre[0] - x).hypot(paint.centre[1] - y) < reach);
        View {
            renderer: self,
            eye: [f64::from(gx), f64::from(gy)],
            forward: [cos, sin],
            // Screen right is the heading turned clockwise.
            right: [sin, -cos],
            paints_in_view,
        }
    }

    /// Draws the whole frame from `pose` into `rgba` (`4 · width · height` bytes).
    pub fn render(&self, pose: Pose, rgba: &mut [u8]) {
        assert_eq!(
            rgba.len(),
            4 * self.width * self.height,
            "frame buffer size"
        );
        let view = self.view(pose);
        for (geometry, line) in self.rows.iter().zip(rgba.chunks_exact_mut(4 * self.width)) {
            let Some(ahead) = geometry.ahead else {
                for pixel in line.chunks_exact_mut(4) {
                    pixel.copy_from_slice(&geometry.sky);
                }
                continue;
            };
            let ([mut gx, mut gy], [step_x, step_y]) = view.row_start(ahead, geometry);
            for pixel in line.chunks_exact_mut(4) {
                pixel.copy_from_slice(&view.ground(geometry, gx, gy));
                gx += step_x;
                gy += step_y;
            }
        }
    }
}

/// Raster coordinates in fixed point: 32 fractional bits of a cell (a step error of 2⁻³³
/// cells stays far below a millimetre across a row).
type Fixed = i64;
const FIXED_BITS: u32 = 32;
const FIXED_ONE: f64 = (1u64 << FIXED_BITS) as f64;
const FIXED_FRACTION: Fixed = (1 << FIXED_BITS) - 1;

/// Rounded half away from zero by a truncating cast: `f64::round` is a libm call on baseline
/// x86-64, and the sparse path converts four values a pixel.
#[inline(always)]
fn to_fixed(cells: f64) -> Fixed {
    let scaled = cells * FIXED_ONE;
    (scaled + 0.5f64.copysign(scaled)) as Fixed
}

/// One frame's viewpoint: shades any pixel on its own (the sparse path).
#[derive(Clone, Copy, Debug)]
pub struct View<'a> {
    renderer: &'a Renderer,
    eye: [f64; 2],
    forward: [f64; 2],
    right: [f64; 2],
    paints_in_view: bool,
}

impl View<'_> {
    /// The colour of pixel (`row`, `column`), exactly as [`Renderer::render`] draws it.
    #[inline]
    pub fn pixel(&self, row: usize, column: usize) -> [u8; 4] {
        let geometry = &self.renderer.rows[row];
        match geometry.ahead {
            None => geometry.sky,
            Some(ahead) => {
                let ([gx, gy], [step_x, step_y]) = self.row_start(ahead, geometry);
                let column = column as Fixed;
                self.ground(geometry, gx + column * step_x, gy + column * step_y)
            }
        }
    }

    /// Raster point of a ground row's first pixel and the step from one column to the next,
    /// in fixed point: the full frame adds steps, a single pixel multiplies, with equal results.
    #[inline(always)]
    fn row_start(&self, ahead: f64, geometry: &RowGeometry) -> ([Fixed; 2], [Fixed; 2]) {
        // Pixel centres: column 0 is half a pixel right of the left edge.
        let first = (0.5 - self.renderer.width as f64 / 2.0) * geometry.lateral_per_column;
        let start = |axis: usize| {
            to_fixed(self.eye[axis] + ahead * self.forward[axis] + first * self.right[axis])
        };
        let step = |axis: usize| to_fixed(geometry.lateral_per_column * self.right[axis]);
        ([start(0), start(1)], [step(0), step(1)])
    }

    #[inline(always)]
    fn ground(&self, geometry: &RowGeometry, gx: Fixed, gy: Fixed) -> [u8; 4] {
        let renderer = self.renderer;
        let palette = &renderer.palette;
        let raster = &renderer.raster;
        // Negative coordinates become huge indices and fail the bound like those past the end.
        let (ix, iy) = (
            (gx >> FIXED_BITS) as u64 as usize,
            (gy >> FIXED_BITS) as u64 as usize,
        );
        if ix >= raster.columns - 1 || iy >= raster.rows - 1 {
            return palette.off_road[3];
        }
        // The bilinear distance lies between the least and greatest corner of its cell, so
        // when the block's whole range is on one side of a limit the block settles the pixel
        // without the full raster, with the same outcome as the bilinear comparison.
        let [low, high] = raster.blocks[(iy / BLOCK) * raster.block_columns + ix / BLOCK];
        let material = if high < geometry.road_block {
            Material::Road
        } else if low >= geometry.road_block && high < geometry.border_block {
            Material::Border
        } else if low >= geometry.border_block {
            Material::OffRoad
        } else {
            // Bilinear, and within a few centimetres of an edge the exact distance, so edges
            // are drawn where the track puts them.
            let fraction = |g: Fixed| (g & FIXED_FRACTION) as f32 / FIXED_ONE as f32;
            let mut distance =
                raster.bilinear(iy * raster.columns + ix, fraction(gx), fraction(gy));
            if (distance - geometry.road_limit).abs() < EXACT_BAND
                || (distance - geometry.border_limit).abs() < EXACT_BAND
            {
                distance = raster.exact_distance(ix, iy, self.world_point(gx, gy));
            }
            if distance < geometry.road_limit {
                Material::Road
            } else if distance < geometry.border_limit {
                Material::Border
            } else {
                Material::OffRoad
            }
        };
        let shade = texture(ix, iy);
        match material {
            Material::Road => {
                if self.paints_in_view
                    && let Some(paint) = self.paint(gx, gy)
                {
                    return paint;
                }
                palette.road[shade]
            }
            Material::Border => palette.border[shade],
            Material::OffRoad => palette.off_road[shade],
        }
    }

    /// World point (metres) of a raster point in fixed point.
    #[inline(always)]
    fn world_point(&self, gx: Fixed, gy: Fixed) -> [f64; 2] {
        let origin = self.renderer.raster.origin;
        let metres = |g: Fixed| g as f64 / FIXED_ONE * f64::from(CELL);
        [origin[0] + metres(gx), origin[1] + metres(gy)]
    }

    /// Start or finish paint at a road point: a red and white checker.
    #[inline(always)]
    fn paint(&self, gx: Fixed, gy: Fixed) -> Option<[u8; 4]> {
        let [x, y] = self.world_point(gx, gy).map(|v| v as f32);
        for paint in &self.renderer.paints {
            let (dx, dy) = (x - paint.centre[0], y - paint.centre[1]);
            let along = dx * paint.tangent[0] + dy * paint.tangent[1];
            if along.abs() < PAINT_HALF_LENGTH {
                let across = dy * paint.tangent[0] - dx * paint.tangent[1];
                let square = ((across / CHECKER).floor() + (along / CHECKER).floor()) as i32;
                return Some(self.renderer.palette.paint[square.rem_euclid(2) as usize]);
            }
        }
        None
    }
}

impl capture::Pixels for View<'_> {
    fn width(&self) -> usize {
        self.renderer.width
    }

    fn height(&self) -> usize {
        self.renderer.height
    }

    #[inline]
    fn rgb(&self, row: usize, column: usize) -> [u8; 3] {
        let [r, g, b, _] = self.pixel(row, column);
        [r, g, b]
    }
}

impl View<'_> {
    /// The ground truth behind a pixel: whether the exact ground point it shows (no raster,
    /// the track's own centreline) is past the road edge this row draws. `None` for sky and
    /// for ground past the draw distance.
    pub fn shows_past_road_edge(&self, track: &Track, row: usize, column: usize) -> Option<bool> {
        let renderer = self.renderer;
        let geometry = &renderer.rows[row];
        let ahead = geometry.ahead? * f64::from(CELL);
        let lateral = (column as f64 + 0.5 - renderer.width as f64 / 2.0)
            * geometry.lateral_per_column
            * f64::from(CELL);
        let eye = [
            renderer.raster.origin[0] + self.eye[0] * f64::from(CELL),
            renderer.raster.origin[1] + self.eye[1] * f64::from(CELL),
        ];
        let point = [
            eye[0] + ahead * self.forward[0] + lateral * self.right[0],
            eye[1] + ahead * self.forward[1] + lateral * self.right[1],
        ];
        let distance = track.project(point).lateral.abs();
        Some(distance * f64::from(UNITS_PER_METRE) >= f64::from(geometry.road_limit))
    }
}

/// A light texture: one of [`SHADES`] brightness steps per raster cell, hashed.
#[inline(always)]
fn texture(ix: usize, iy: usize) -> usize {
    let key = (ix as u32).wrapping_mul(0x9E37_79B1) ^ (iy as u32).wrapping_mul(0x85EB_CA77);
    (key.wrapping_mul(0xC2B2_AE3D) >> 29) as usize
}

#[cfg(test)]
mod tests {
    use super::*;

    fn renderer(width: usize, height: usize) -> (Track, Renderer) {
        let track = crate::catalogue::find("oval").unwrap();
        let renderer = Renderer::standard(&track, width, height);
        (track, renderer)
    }

    fn is_black(pixel: [u8; 4]) -> bool {
        pixel[..3].iter().all(|&c| c < 55)
    }

    #[test]
    fn sparse_pixels_equal_the_full_frame() {
        let (_, renderer) = renderer(958, 488);
        let pose = Pose {
            position: [180.0, 2.5],
            heading: 0.3,
        };
        let mut frame = vec![0; 4 * 958 * 488];
        renderer.render(pose, &mut frame);
        let view = renderer.view(pose);
        for row in (0..488).step_by(7) {
            for column in (0..958).step_by(5) {
                let at = 4 * (row * 958 + column);
                assert_eq!(
                    view.pixel(row, column),
                    frame[at..at + 4],
                    "({row}, {column})"
                );
            }
        }
    }

    #[test]
    fn border_is_drawn_where_its_projection_says_within_a_pixel() {
        for (width, height) in [(958, 488), (256, 128)] {
            let (track, renderer) = renderer(width, height);
            let lateral = 1.7; // car left of the centreline, on the first straight
            let view = renderer.view(Pose {
                position: [60.0, lateral],
                heading: 0.0,
            });
            let camera = Camera::default();
            let focal = (width as f64 / 2.0) / (camera.fov_degrees.to_radians() / 2.0).tan();
            for row in [height * 44 / 49, height * 3 / 4, height * 2 / 3] {
                let below = row as f64 + 0.5 - camera.horizon * height as f64;
                let ahead = camera.height * focal / below;
                // The right border's inner edge is half_width + lateral to the right.
                let edge = width as f64 / 2.0 + (track.half_width + lateral) * focal / ahead - 0.5;
                let first_black = (width / 2..width).find(|&c| is_black(view.pixel(row, c)));
                if edge >= width as f64 - 1.0 {
                    assert_eq!(first_black, None, "{width}×{height} row {row}");
                    continue;
                }
                let first_black = first_black.expect("border in view") as f64;
                assert!(
                    (first_black - edge.ceil()).abs() <= 1.0,
                    "{width}×{height} row {row}: border at column {first_black}, projected at {edge:.2}"
                );
            }
        }
    }

    #[test]
    fn only_borders_are_black_whatever_the_appearance() {
        for seed in 0..10 {
            let palette = Palette::new(Appearance::varied(seed));
            assert!(palette.border.iter().all(|&c| is_black(c)));
            for colour in palette
                .road
                .iter()
                .chain(&palette.off_road)
                .chain(&palette.paint)
            {
                assert!(!is_black(*colour), "seed {seed}: {colour:?}");
            }
        }
    }

    #[test]
    fn raster_distance_matches_the_track() {
        let track = crate::catalogue::find("classic").unwrap();
        let raster = Raster::new(&track);
        for k in (0..track.points.len()).step_by(97) {
            let [x, y] = track.points[k];
            let h = track.headings[k];
            let probe = [x - 5.0 * h.sin(), y + 5.0 * h.cos()];
            let d = raster.distance(probe).unwrap();
            assert!((d - 5.0).abs() < 0.05, "sample {k}: {d}");
        }
    }
}
