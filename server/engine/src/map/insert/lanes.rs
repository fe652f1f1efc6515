//! The scan-update walk, eight rays at a time in AVX-512 lanes ([`walk8`]) or four in AVX2
//! lanes ([`walk4`]).
//!
//! [`walk8`] steps eight rays in lock-step, one per 64-bit lane, with the same f64 sums and
//! comparisons as the scalar walk in `insert.rs` ([the exact walk](crate::map#the-exact-walk):
//! `tMax` and `tDelta` per axis, ties to z, then y). The axis of every step is a lane mask, so
//! choosing it costs no branch, which is what the scalar walk spends most of its time
//! mispredicting. A lane whose ray ends takes the next ray at once, so the lanes stay busy.
//!
//! Each lane keeps the marks of its ray's current z-slice of the current brick in a 64-bit
//! word, as the scalar walk does in a register. When the ray leaves the slice, leaves the
//! brick or ends, the word goes to a [`Log`] with the slice it belongs to; the caller ORs
//! the log into its bricks whenever it fills up ([`LOG_ENTRIES`], so that it stays in the
//! cache) and at the end. Bricks are named in the log by their offset from the
//! origin's brick, packed into 20 bits per axis ([`fits8`] says whether a scan's bounds
//! allow that).
//!
//! The walk ends a ray where the scalar one does: at the end key, which here is when every
//! axis has taken as many steps as separate the origin's key from the end key (keys move
//! only towards the end, one step at a time), or once every `tMax` is past the ray's
//! length. The results are the scalar walk's, bit for bit; the engine tests compare the two
//! on recordings and random scans.
//!
//! [`walk4`] does the same four rays at a time in 256-bit registers. Without AVX-512's mask
//! registers and compress instruction, the masks are vectors and a table of lane orders
//! packs the log entries; with only 16 registers, each lane's key offset from the origin
//! brick's first key is one packed word (its bricks and slices are read off it), and so
//! are the steps left to the end key.
//!
//! Only x86-64 CPUs have the lanes: AVX-512 F and VL for eight ([`available8`]), AVX2 for
//! four ([`available4`]); elsewhere the scalar walk runs.

#![allow(unsafe_code)]

use std::arch::x86_64::{
    __m256d, __m256i, __m512d, __m512i, _mm256_add_epi64, _mm256_add_pd, _mm256_and_pd,
    _mm256_and_si256, _mm256_andnot_pd, _mm256_andnot_si256, _mm256_blendv_epi8, _mm256_blendv_pd,
    _mm256_castpd_si256, _mm256_castsi256_pd, _mm256_cmp_pd, _mm256_cmpeq_epi32_mask,
    _mm256_cmpeq_epi64, _mm256_cmpgt_epu32_mask, _mm256_loadu_si256, _mm256_mask_add_epi32,
    _mm256_mask_mov_epi32, _mm256_mask_sub_epi32, _mm256_movemask_pd, _mm256_or_pd,
    _mm256_or_si256, _mm256_permutevar8x32_epi32, _mm256_set1_epi32, _mm256_set1_epi64x,
    _mm256_set1_pd, _mm256_setr_epi64x, _mm256_setzero_pd, _mm256_setzero_si256, _mm256_slli_epi32,
    _mm256_slli_epi64, _mm256_sllv_epi64, _mm256_srli_epi64, _mm256_storeu_si256, _mm256_sub_epi64,
    _mm256_xor_si256, _mm512_cmp_pd_mask, _mm512_cvtepu32_epi64, _mm512_mask_add_epi64,
    _mm512_mask_add_pd, _mm512_mask_mov_epi64, _mm512_mask_mov_pd, _mm512_maskz_compress_epi64,
    _mm512_maskz_mov_epi64, _mm512_or_si512, _mm512_set1_epi64, _mm512_set1_pd, _mm512_setzero_pd,
    _mm512_setzero_si512, _mm512_slli_epi64, _mm512_sllv_epi64, _mm512_storeu_si512, _CMP_GT_OQ,
    _CMP_LT_OQ,
};

use super::Walk;
use crate::map::key::Key;
use crate::map::tree::brick_coord;

/// Bits per axis of a packed brick offset.
const FIELD_BITS: u32 = 20;
/// Added to each axis's offset, so that every field is positive.
const FIELD_BIAS: i64 = 1 << (FIELD_BITS - 1);
const FIELD_MASK: u64 = (1 << FIELD_BITS) - 1;

/// Whether this CPU has the lanes.
pub(crate) fn available8() -> bool {
    std::arch::is_x86_feature_detected!("avx512f")
        && std::arch::is_x86_feature_detected!("avx512vl")
        && std::arch::is_x86_feature_detected!("popcnt")
}

/// Whether every brick between the key bounds `lo` and `hi` of a scan (which hold its
/// origin `ko`) can be named by its packed offset from the origin's brick. A ray may step
/// one voxel past its end key before its length stops it, hence the spare brick.
pub(crate) fn fits8(ko: Key, lo: Key, hi: Key) -> bool {
    let (o, l, h) = (brick_coord(ko), brick_coord(lo), brick_coord(hi));
    let reach = FIELD_BIAS - 2;
    (0..3).all(|i| i64::from(o[i] - l[i]) <= reach && i64::from(h[i] - o[i]) <= reach)
}

/// How a [`Log`]'s slices are packed.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
enum Packing {
    /// Eight lanes: the brick's offset from the origin's brick in 20-bit fields, shifted
    /// left by 3, or'd with the slice.
    #[default]
    Eight,
    /// Four lanes: the key's offset from the origin brick's first key (plus a bias) in
    /// 21-bit fields, with the key's x and y place in the brick cleared.
    Four,
}

/// Entries of a [`Log`] (512 KiB).
pub(crate) const LOG_ENTRIES: usize = 1 << 15;

/// What the lanes marked: one entry per z-slice of a brick a ray passed through (the same
/// slice may come more than once).
#[derive(Debug, Default)]
pub(crate) struct Log {
    /// How the walk that filled it packs its slices.
    packing: Packing,
    /// Packed brick offset from the origin's brick, shifted left by 3, or'd with the slice.
    slices: Vec<u64>,
    /// The slice's marks, bit `x + 8y`.
    marks: Vec<u64>,
    len: usize,
}

impl Log {
    /// Calls `f` with each entry: the packed brick (see [`Self::brick`]), the slice (0..8)
    /// and its marks. One loop per packing, so that each has its shifts as constants.
    #[inline]
    pub(crate) fn for_each(&self, mut f: impl FnMut(u64, usize, u64)) {
        let entries = self.slices[..self.len].iter().zip(&self.marks[..self.len]);
        match self.packing {
            Packing::Eight => entries.for_each(|(&s, &m)| f(s >> 3, (s & 7) as usize, m)),
            Packing::Four => {
                let z = 2 * FOUR_BITS;
                entries.for_each(|(&s, &m)| f(s & !(7 << z), ((s >> z) & 7) as usize, m));
            }
        }
    }

    /// The brick coordinate of a packed brick (from [`Self::for_each`]) of a walk from the
    /// origin key `ko`.
    pub(crate) fn brick(&self, ko: Key, packed: u64) -> Key {
        let o = brick_coord(ko);
        let axis = |i: usize| {
            if self.packing == Packing::Four {
                let field = (packed >> (FOUR_BITS as usize * i)) & FOUR_MASK;
                o[i] + ((field as i64 - FOUR_BIAS) >> 3) as i32
            } else {
                let field = (packed >> (FIELD_BITS as usize * i)) & FIELD_MASK;
                o[i] + (field as i64 - FIELD_BIAS) as i32
            }
        };
        [axis(0), axis(1), axis(2)]
    }

    /// Empties the log for a walk that packs its slices so, with room for [`LOG_ENTRIES`].
    fn start(&mut self, packing: Packing) {
        self.packing = packing;
        self.slices.resize(LOG_ENTRIES, 0);
        self.marks.resize(LOG_ENTRIES, 0);
        self.len = 0;
    }
}

/// Walks `rays` (all from the origin key `ko`, with bounds that [`fits8`]), handing `log` to
/// `take` each time it fills up and once at the end. Panics if the CPU lacks the lanes:
/// check [`available8`] first.
pub(crate) fn walk8(rays: &[Walk], ko: Key, log: &mut Log, take: &mut dyn FnMut(&Log)) {
    assert!(available8(), "the lane walk needs AVX-512 F and VL");
    // SAFETY: `walk_lanes` is compiled for AVX-512 F and VL and popcnt, and the assert
    // above checked at run time that this CPU has all three.
    unsafe { walk_lanes(rays, ko, log, take) }
}

/// The per-lane state that changes when a lane takes a new ray.
struct Lanes {
    t: [__m512d; 3],
    delta: [__m512d; 3],
    len: __m512d,
    /// Steps left per axis to the end key (-1 before a lane's first ray).
    left: [__m256i; 3],
    step: [__m256i; 3],
    /// The key inside the current brick, 0..8 per axis.
    local: [__m256i; 3],
    /// The packed brick offset, and what one step on each axis adds to it.
    brick: __m512i,
    brick_step: [__m512i; 3],
}

#[target_feature(enable = "avx512f,avx512vl,popcnt")]
fn walk_lanes(rays: &[Walk], ko: Key, log: &mut Log, take: &mut dyn FnMut(&Log)) {
    log.start(Packing::Eight);
    let inf = _mm512_set1_pd(f64::INFINITY);
    let idle = _mm256_set1_epi32(-1);
    let zero = _mm256_setzero_si256();
    let origin_brick =
        _mm512_set1_epi64(FIELD_BIAS | FIELD_BIAS << FIELD_BITS | FIELD_BIAS << (2 * FIELD_BITS));
    let mut s = Lanes {
        t: [inf; 3],
        delta: [_mm512_setzero_pd(); 3],
        len: inf,
        left: [idle; 3],
        step: [zero; 3],
        local: [zero; 3],
        brick: origin_brick,
        brick_step: [_mm512_setzero_si512(); 3],
    };
    let one = _mm256_set1_epi32(1);
    let seven = _mm256_set1_epi32(7);
    let bit = _mm512_set1_epi64(1);
    let mut marks = _mm512_setzero_si512();
    let mut live: u8 = 0;
    let mut next = 0;
    loop {
        // Idle lanes take the next rays.
        let mut free = !live;
        while free != 0 && next < rays.len() {
            let lane: u8 = 1 << free.trailing_zeros();
            load(&mut s, lane, &rays[next], ko, origin_brick);
            next += 1;
            free &= !lane;
            live |= lane;
        }
        if live == 0 {
            break;
        }
        if log.len > LOG_ENTRIES - 8 {
            take(log);
            log.len = 0;
        }
        // The log in locals while stepping: the loop holds no call and no reload.
        let mut n = log.len;
        let (marks_at, slices_at) = (log.marks.as_mut_ptr(), log.slices.as_mut_ptr());
        let room = log.marks.len().min(log.slices.len());
        let done = loop {
            // Mark the current voxel in its slice's word.
            let [lx, ly, lz] = s.local;
            let index = _mm256_or_si256(lx, _mm256_slli_epi32::<3>(ly));
            marks = _mm512_or_si512(marks, _mm512_sllv_epi64(bit, _mm512_cvtepu32_epi64(index)));
            let slice = _mm512_or_si512(_mm512_slli_epi64::<3>(s.brick), _mm512_cvtepu32_epi64(lz));
            // One step per lane: the axis with the smallest tMax, ties to z, then y.
            let [tx, ty, tz] = s.t;
            let xy = _mm512_cmp_pd_mask::<_CMP_LT_OQ>(tx, ty);
            let xz = _mm512_cmp_pd_mask::<_CMP_LT_OQ>(tx, tz);
            let yz = _mm512_cmp_pd_mask::<_CMP_LT_OQ>(ty, tz);
            let ax = xy & xz;
            let ay = !xy & yz;
            let az = !(ax | ay);
            let axes = [ax, ay, az];
            for (i, &m) in axes.iter().enumerate() {
                s.t[i] = _mm512_mask_add_pd(s.t[i], m, s.t[i], s.delta[i]);
                s.left[i] = _mm256_mask_sub_epi32(s.left[i], m, s.left[i], one);
                s.local[i] = _mm256_mask_add_epi32(s.local[i], m, s.local[i], s.step[i]);
            }
            let [rx, ry, rz] = s.left;
            let at_end =
                _mm256_cmpeq_epi32_mask(_mm256_or_si256(_mm256_or_si256(rx, ry), rz), zero);
            let [tx, ty, tz] = s.t;
            let past = _mm512_cmp_pd_mask::<_CMP_GT_OQ>(tx, s.len)
                & _mm512_cmp_pd_mask::<_CMP_GT_OQ>(ty, s.len)
                & _mm512_cmp_pd_mask::<_CMP_GT_OQ>(tz, s.len);
            let done = (at_end | past) & live;
            let [lx, ly, lz] = s.local;
            let left_brick =
                _mm256_cmpgt_epu32_mask(_mm256_or_si256(_mm256_or_si256(lx, ly), lz), seven);
            // A lane that changed slice or brick, or ended, hands its word to the log.
            let out = (az | left_brick | done) & live;
            // SAFETY: each store writes 8 u64s at entry n of its table. Invariants:
            // - `Log::start` sized both tables to LOG_ENTRIES (`room`), and nothing resizes
            //   them while the raw pointers live (the loop holds no call that sees `log`);
            // - n <= LOG_ENTRIES - 8 when a step starts: the log is handed over and
            //   emptied before the loop when fuller, and the loop breaks once a step leaves
            //   it fuller, since a step adds at most 8 entries (one per lane).
            debug_assert!(n + 8 <= room, "log entry {n} of {room}");
            unsafe {
                let at = marks_at.add(n);
                _mm512_storeu_si512(at.cast(), _mm512_maskz_compress_epi64(out, marks));
                let at = slices_at.add(n);
                _mm512_storeu_si512(at.cast(), _mm512_maskz_compress_epi64(out, slice));
            }
            n += out.count_ones() as usize;
            marks = _mm512_maskz_mov_epi64(!out, marks);
            for (i, &axis) in axes.iter().enumerate() {
                let m = left_brick & axis;
                s.brick = _mm512_mask_add_epi64(s.brick, m, s.brick, s.brick_step[i]);
                s.local[i] = _mm256_and_si256(s.local[i], seven);
            }
            if done != 0 || n > LOG_ENTRIES - 8 {
                break done;
            }
        };
        log.len = n;
        // A finished lane steps on idle until it takes a ray: `live` keeps it out of the
        // log and from ending again.
        live &= !done;
    }
    take(log);
}

/// Puts `ray` into the lanes of `lane` (one bit).
#[target_feature(enable = "avx512f,avx512vl")]
fn load(s: &mut Lanes, lane: u8, ray: &Walk, ko: Key, origin_brick: __m512i) {
    let f = |v: &mut __m512d, x: f64| *v = _mm512_mask_mov_pd(*v, lane, _mm512_set1_pd(x));
    let i32s = |v: &mut __m256i, x: i32| *v = _mm256_mask_mov_epi32(*v, lane, _mm256_set1_epi32(x));
    for (i, &k) in ko.iter().enumerate() {
        f(&mut s.t[i], ray.t_max[i]);
        f(&mut s.delta[i], ray.t_delta[i]);
        i32s(&mut s.left[i], (ray.end[i] - ray.k[i]).abs());
        i32s(&mut s.step[i], ray.step[i]);
        i32s(&mut s.local[i], k & 7);
        let packed = i64::from(ray.step[i]) << (FIELD_BITS as usize * i);
        s.brick_step[i] = _mm512_mask_mov_epi64(s.brick_step[i], lane, _mm512_set1_epi64(packed));
    }
    f(&mut s.len, ray.len);
    s.brick = _mm512_mask_mov_epi64(s.brick, lane, origin_brick);
}

// Four rays at a time in AVX2 (256-bit) lanes.

/// Bits per axis of the AVX2 walk's packed key offsets (from the origin brick's first key).
const FOUR_BITS: u32 = 21;
/// Added to each axis's offset so that every field is positive (a multiple of 8, so the
/// low 3 bits of a field are the key's place in its brick).
const FOUR_BIAS: i64 = 1 << (FOUR_BITS - 1);
const FOUR_MASK: u64 = (1 << FOUR_BITS) - 1;
/// [`FOUR_BITS`] as a shift count.
const FOUR_BITS_I: i32 = FOUR_BITS as i32;

/// Whether this CPU has the four-ray lanes.
pub(crate) fn available4() -> bool {
    std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("popcnt")
}

/// [`fits8`] for the four-ray lanes: keys within 2^20 - 16 voxels of the origin brick's
/// first key on each axis, so that steps left per axis stay below 2^20.
pub(crate) fn fits4(ko: Key, lo: Key, hi: Key) -> bool {
    let base = brick_coord(ko).map(|b| i64::from(b) << 3);
    let reach = FOUR_BIAS - 16;
    (0..3).all(|i| base[i] - i64::from(lo[i]) <= reach && i64::from(hi[i]) - base[i] <= reach)
}

/// For each 4-bit lane mask, the 32-bit lane order that moves its 64-bit lanes to the front.
const COMPRESS4: [[i32; 8]; 16] = {
    let mut t = [[0i32; 8]; 16];
    let mut m = 0;
    while m < 16 {
        let mut out = 0;
        let mut lane = 0usize;
        while lane < 4 {
            if m >> lane & 1 == 1 {
                t[m][2 * out] = 2 * lane as i32;
                t[m][2 * out + 1] = 2 * lane as i32 + 1;
                out += 1;
            }
            lane += 1;
        }
        m += 1;
    }
    t
};

/// [`walk8`]'s walk four rays at a time with AVX2. Panics if the CPU lacks it: check
/// [`available4`] first.
pub(crate) fn walk4(rays: &[Walk], ko: Key, log: &mut Log, take: &mut dyn FnMut(&Log)) {
    assert!(available4(), "the four-ray lane walk needs AVX2");
    // SAFETY: `walk_lanes4` is compiled for AVX2 and popcnt, and the assert above checked
    // at run time that this CPU has both.
    unsafe { walk_lanes4(rays, ko, log, take) }
}

#[target_feature(enable = "avx2,popcnt")]
fn walk_lanes4(rays: &[Walk], ko: Key, log: &mut Log, take: &mut dyn FnMut(&Log)) {
    log.start(Packing::Four);
    let inf = _mm256_set1_pd(f64::INFINITY);
    let ones = _mm256_set1_epi64x(-1);
    let zero = _mm256_setzero_si256();
    let mut t = [inf; 3];
    let mut delta = [_mm256_setzero_pd(); 3];
    let mut len = inf;
    let mut left = ones;
    let mut koff = zero;
    let mut kstep = [zero; 3];
    let units: [__m256i; 3] = [0, 1, 2].map(|i| _mm256_set1_epi64x(1 << (FOUR_BITS * i)));
    let seven = _mm256_set1_epi64x(7);
    let bit3 = _mm256_set1_epi64x(8 | 8 << FOUR_BITS | 8 << (2 * FOUR_BITS));
    let xy_local = _mm256_set1_epi64x(7 | 7 << FOUR_BITS);
    let one = _mm256_set1_epi64x(1);
    let lane_bits = _mm256_setr_epi64x(1, 2, 4, 8);
    let origin = {
        let f = |i: usize| (FOUR_BIAS + i64::from(ko[i] & 7)) << (FOUR_BITS as usize * i);
        _mm256_set1_epi64x(f(0) | f(1) | f(2))
    };
    let mut marks = zero;
    let mut live: i32 = 0;
    let mut next = 0;
    loop {
        let mut free = !live & 15;
        while free != 0 && next < rays.len() {
            let l = free.trailing_zeros() as usize;
            let ray = &rays[next];
            next += 1;
            let lane = _mm256_cmpeq_epi64(
                _mm256_and_si256(_mm256_set1_epi64x(1 << l), lane_bits),
                lane_bits,
            );
            let lanef = _mm256_castsi256_pd(lane);
            let put = |v: __m256i, x: i64| _mm256_blendv_epi8(v, _mm256_set1_epi64x(x), lane);
            let putf = |v: __m256d, x: f64| _mm256_blendv_pd(v, _mm256_set1_pd(x), lanef);
            let mut l_packed = 0i64;
            for i in 0..3 {
                t[i] = putf(t[i], ray.t_max[i]);
                delta[i] = putf(delta[i], ray.t_delta[i]);
                kstep[i] = put(kstep[i], i64::from(ray.step[i]) << (FOUR_BITS as usize * i));
                l_packed += i64::from((ray.end[i] - ray.k[i]).abs()) << (FOUR_BITS as usize * i);
            }
            len = putf(len, ray.len);
            left = put(left, l_packed);
            koff = _mm256_blendv_epi8(koff, origin, lane);
            free &= !(1 << l);
            live |= 1 << l;
        }
        if live == 0 {
            break;
        }
        if log.len > LOG_ENTRIES - 4 {
            take(log);
            log.len = 0;
        }
        let livev = _mm256_cmpeq_epi64(
            _mm256_and_si256(_mm256_set1_epi64x(live.into()), lane_bits),
            lane_bits,
        );
        let mut n = log.len;
        let (marks_at, slices_at) = (log.marks.as_mut_ptr(), log.slices.as_mut_ptr());
        let room = log.marks.len().min(log.slices.len());
        let done = loop {
            let lx = _mm256_and_si256(koff, seven);
            let ly = _mm256_and_si256(_mm256_srli_epi64::<FOUR_BITS_I>(koff), seven);
            let index = _mm256_or_si256(lx, _mm256_slli_epi64::<3>(ly));
            marks = _mm256_or_si256(marks, _mm256_sllv_epi64(one, index));
            let slice = _mm256_andnot_si256(xy_local, koff);
            let [tx, ty, tz] = t;
            let xy = _mm256_cmp_pd::<_CMP_LT_OQ>(tx, ty);
            let xz = _mm256_cmp_pd::<_CMP_LT_OQ>(tx, tz);
            let yz = _mm256_cmp_pd::<_CMP_LT_OQ>(ty, tz);
            let ax = _mm256_and_pd(xy, xz);
            let ay = _mm256_andnot_pd(xy, yz);
            let az = _mm256_andnot_pd(_mm256_or_pd(ax, ay), _mm256_castsi256_pd(ones));
            let axes = [ax, ay, az].map(|m| _mm256_castpd_si256(m));
            t[0] = _mm256_add_pd(tx, _mm256_and_pd(ax, delta[0]));
            t[1] = _mm256_add_pd(ty, _mm256_and_pd(ay, delta[1]));
            t[2] = _mm256_add_pd(tz, _mm256_and_pd(az, delta[2]));
            let pick = |v: [__m256i; 3]| {
                _mm256_or_si256(
                    _mm256_or_si256(
                        _mm256_and_si256(axes[0], v[0]),
                        _mm256_and_si256(axes[1], v[1]),
                    ),
                    _mm256_and_si256(axes[2], v[2]),
                )
            };
            left = _mm256_sub_epi64(left, pick(units));
            let old = koff;
            koff = _mm256_add_epi64(koff, pick(kstep));
            let at_end = _mm256_cmpeq_epi64(left, zero);
            let [tx, ty, tz] = t;
            let past = _mm256_and_pd(
                _mm256_and_pd(
                    _mm256_cmp_pd::<_CMP_GT_OQ>(tx, len),
                    _mm256_cmp_pd::<_CMP_GT_OQ>(ty, len),
                ),
                _mm256_cmp_pd::<_CMP_GT_OQ>(tz, len),
            );
            let done = _mm256_and_si256(_mm256_or_si256(at_end, _mm256_castpd_si256(past)), livev);
            let stay =
                _mm256_cmpeq_epi64(_mm256_and_si256(_mm256_xor_si256(old, koff), bit3), zero);
            let out = _mm256_and_si256(
                _mm256_or_si256(
                    _mm256_or_si256(axes[2], _mm256_andnot_si256(stay, ones)),
                    done,
                ),
                livev,
            );
            let om = _mm256_movemask_pd(_mm256_castsi256_pd(out)) as usize;
            // SAFETY: each store writes 4 u64s at entry n of its table, and the load reads
            // row `om` of COMPRESS4. Invariants:
            // - `Log::start` sized both tables to LOG_ENTRIES (`room`), and nothing resizes
            //   them while the raw pointers live (the loop holds no call that sees `log`);
            // - n <= LOG_ENTRIES - 4 when a step starts: the log is handed over and
            //   emptied before the loop when fuller, and the loop breaks once a step leaves
            //   it fuller, since a step adds at most 4 entries (one per lane);
            // - `om` is a 4-bit movemask, < 16 = COMPRESS4.len().
            debug_assert!(n + 4 <= room, "log entry {n} of {room}");
            debug_assert!(om < COMPRESS4.len());
            unsafe {
                let order = _mm256_loadu_si256(COMPRESS4[om].as_ptr().cast());
                _mm256_storeu_si256(
                    marks_at.add(n).cast(),
                    _mm256_permutevar8x32_epi32(marks, order),
                );
                _mm256_storeu_si256(
                    slices_at.add(n).cast(),
                    _mm256_permutevar8x32_epi32(slice, order),
                );
            }
            n += om.count_ones() as usize;
            marks = _mm256_andnot_si256(out, marks);
            let dm = _mm256_movemask_pd(_mm256_castsi256_pd(done));
            if dm != 0 || n > LOG_ENTRIES - 4 {
                break dm;
            }
        };
        log.len = n;
        live &= !done;
    }
    take(log);
}
