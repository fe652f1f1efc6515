//! The 256 colours every picture uses: fixed ones for unknown and free space, slices and
//! the plan overlays, then a viridis-like height ramp.

/// White: unknown space (and the background).
pub const UNKNOWN_RGB: [u8; 3] = [255, 255, 255];
/// Light grey: free space.
pub const FREE_RGB: [u8; 3] = [215, 215, 215];
/// Near black: occupied space in a slice.
pub const SLICE_OCCUPIED_RGB: [u8; 3] = [30, 30, 30];
/// Orange: corridor box outlines ([`plan`](super::plan)).
pub const CORRIDOR_RGB: [u8; 3] = [255, 127, 0];
/// Red: the trajectory ([`plan`](super::plan)).
pub const TRAJECTORY_RGB: [u8; 3] = [220, 0, 0];
/// Blue: the start marker ([`plan`](super::plan)).
pub const START_RGB: [u8; 3] = [0, 0, 255];
/// Magenta: the goal marker ([`plan`](super::plan)).
pub const GOAL_RGB: [u8; 3] = [255, 0, 255];
/// Black: text, axes, frames and the scale bar of a [`figure`](super::figure).
pub const INK_RGB: [u8; 3] = [0, 0, 0];
/// Pale blue-grey: the dotted grid of a [`figure`](super::figure), drawn on unknown space
/// only.
pub const GRID_RGB: [u8; 3] = [170, 190, 230];

/// Palette index of [`UNKNOWN_RGB`].
pub(super) const UNKNOWN: u8 = 0;
/// Palette index of [`FREE_RGB`].
pub(super) const FREE: u8 = 1;
/// Palette index of [`SLICE_OCCUPIED_RGB`].
pub(super) const SLICE_OCCUPIED: u8 = 2;
/// Palette index of [`CORRIDOR_RGB`].
pub(super) const CORRIDOR: u8 = 3;
/// Palette index of [`TRAJECTORY_RGB`].
pub(super) const TRAJECTORY: u8 = 4;
/// Palette index of [`START_RGB`].
pub(super) const START: u8 = 5;
/// Palette index of [`GOAL_RGB`].
pub(super) const GOAL: u8 = 6;
/// Palette index of [`INK_RGB`].
pub(super) const INK: u8 = 7;
/// Palette index of [`GRID_RGB`].
pub(super) const GRID: u8 = 8;
/// First palette index of the height ramp.
pub(super) const RAMP_FIRST: u8 = 9;
/// Number of ramp entries (indices `RAMP_FIRST..=255`; odd, so that the ramp has a middle).
pub(super) const RAMP_LEN: usize = 256 - RAMP_FIRST as usize;

/// Quantile of the occupied leaves' heights at the low (purple) end of the colour ramp.
pub const RAMP_LOW_QUANTILE: f64 = 0.02;
/// Quantile of the occupied leaves' heights at the high (yellow) end of the colour ramp.
pub const RAMP_HIGH_QUANTILE: f64 = 0.98;

/// Viridis, sampled at 0, 0.1, .., 1 (matplotlib's values).
const VIRIDIS: [[u8; 3]; 11] = [
    [0x44, 0x01, 0x54],
    [0x48, 0x24, 0x75],
    [0x41, 0x44, 0x87],
    [0x35, 0x5f, 0x8d],
    [0x2a, 0x78, 0x8e],
    [0x21, 0x91, 0x8c],
    [0x22, 0xa8, 0x84],
    [0x44, 0xbf, 0x70],
    [0x7a, 0xd1, 0x51],
    [0xbd, 0xdf, 0x26],
    [0xfd, 0xe7, 0x25],
];

/// The viridis-like colour at `t` in `[0, 1]` (clamped), interpolated linearly between
/// the table's samples.
#[must_use]
pub fn ramp_colour(t: f64) -> [u8; 3] {
    let t = if t.is_nan() { 0.0 } else { t.clamp(0.0, 1.0) };
    let x = t * (VIRIDIS.len() - 1) as f64;
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
    let i = (x.floor() as usize).min(VIRIDIS.len() - 2);
    let f = x - i as f64;
    let mut out = [0u8; 3];
    for (c, o) in out.iter_mut().enumerate() {
        let a = f64::from(VIRIDIS[i][c]);
        let b = f64::from(VIRIDIS[i + 1][c]);
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        {
            *o = (a + (b - a) * f).round().clamp(0.0, 255.0) as u8;
        }
    }
    out
}

/// The 256-entry palette: unknown, free, slice-occupied, the plan overlays, ink and grid,
/// then the height ramp.
pub(super) fn palette() -> Vec<[u8; 3]> {
    let mut p = vec![
        UNKNOWN_RGB,
        FREE_RGB,
        SLICE_OCCUPIED_RGB,
        CORRIDOR_RGB,
        TRAJECTORY_RGB,
        START_RGB,
        GOAL_RGB,
        INK_RGB,
        GRID_RGB,
    ];
    p.extend((0..RAMP_LEN).map(|i| ramp_colour(i as f64 / (RAMP_LEN - 1) as f64)));
    p
}

/// The palette index for height `z` on the ramp `z_lo..z_hi`.
pub(super) fn ramp_index(z: f64, z_lo: f64, z_hi: f64) -> u8 {
    let t = if z_hi > z_lo {
        (z - z_lo) / (z_hi - z_lo)
    } else {
        0.5
    };
    let t = if t.is_nan() { 0.0 } else { t.clamp(0.0, 1.0) };
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
    let i = (t * (RAMP_LEN - 1) as f64).round() as u8;
    RAMP_FIRST + i
}
