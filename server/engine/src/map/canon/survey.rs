//! The survey and the writers on every thread: bricks put off by the walk above brick
//! level ([`PutOff`]), taken on up to `threads` threads, the [`Survey`] of the whole
//! canonical tree, and [`Spliced`] output in pre-order; and the `.bt` cutoff.

use std::ops::ControlFlow;

use super::brick::uniform;
use super::{BrickCanon, CanonNode, CanonVisit};
use crate::map::model::SensorModel;
use crate::map::tree::{Brick, Octree, Summary};

/// A stored brick that a walk of the tree above brick level put off, to be taken whole
/// afterwards, maybe on another thread ([`Octree::take_bricks`]): its id, depth and lowest
/// key, and `at`, the length of the walk's own output when it reached the brick (where the
/// brick's output goes).
#[derive(Clone, Copy, Debug)]
pub(crate) struct PutOff {
    pub id: u32,
    pub t: u32,
    pub lo: [i64; 3],
    pub at: usize,
}

/// Bricks a thread of [`Octree::take_bricks`] is started for, at least: about a
/// millisecond of deriving, against tens of microseconds to start a scoped thread. One in
/// the unit tests, so that small maps take the threaded path too.
const MIN_SHARE_BRICKS: usize = if cfg!(test) { 1 } else { 1024 };

/// Bricks a writing walk puts off before it writes them ([`Spliced`]): the window of
/// output held at once.
const WINDOW_BRICKS: usize = if cfg!(test) { 5 } else { 8192 };

impl Octree {
    /// Runs `work` on each brick of `bricks`, in order, on up to `threads` threads: each
    /// takes one run of consecutive bricks, with a [`BrickCanon`] and a state (made by
    /// `init`) of its own; this thread takes the first. Returns the states in the runs'
    /// order, one when the list is too short to share.
    pub(crate) fn take_bricks<S: Send>(
        &self,
        bricks: &[PutOff],
        threads: usize,
        mut init: impl FnMut() -> S,
        work: impl Fn(&mut S, &Brick, &mut BrickCanon, &PutOff) + Sync,
    ) -> Vec<S> {
        let threads = threads.min(bricks.len() / MIN_SHARE_BRICKS).max(1);
        let per = bricks.len().div_ceil(threads).max(1);
        let run = |part: &[PutOff], state: &mut S| {
            let mut canon = BrickCanon::new();
            for p in part {
                work(state, self.brick(p.id), &mut canon, p);
            }
        };
        let mut states: Vec<S> = (0..threads).map(|_| init()).collect();
        let mut jobs = bricks.chunks(per).zip(states.iter_mut());
        let first = jobs.next();
        if threads == 1 {
            if let Some((part, state)) = first {
                run(part, state);
            }
            return states;
        }
        std::thread::scope(|sc| {
            for (part, state) in jobs {
                let run = &run;
                sc.spawn(move || run(part, state));
            }
            if let Some((part, state)) = first {
                run(part, state);
            }
        });
        states
    }

    /// One walk of the whole canonical tree ([`Survey`]): the tree above brick level on
    /// this thread, the bricks on up to `threads`.
    ///
    /// With `keep_ot`, each brick's `.ot` records are kept too ([`Survey::ot`]), derived in
    /// the same pass.
    pub(crate) fn survey<'a>(
        &self,
        model: &'a SensorModel,
        threads: usize,
        keep_ot: bool,
    ) -> Survey<'a> {
        let mut top = SurveyTop {
            survey: Survey::new(model, self.depth, keep_ot),
            bricks: Vec::new(),
        };
        let _ = self.walk_canonical(&mut top);
        let mut survey = top.survey;
        survey.uniform4 = vec![0; self.bricks.len()];
        // Counted in id order, not the walk's: the bricks and their values were allocated
        // about in that order, so memory is read about in address order, which the
        // hardware prefetches, instead of all over the heap (the VLP-16 rotation's survey:
        // 11.7 -> 9.6 ms, medians of 9 alternated runs). Kept `.ot` records stay in the
        // walk's order, so that the write copies them out in one sweep.
        let mut bricks = top.bricks;
        if !keep_ot {
            bricks.sort_unstable_by_key(|p| p.id);
        }
        let parts = self.take_bricks(
            &bricks,
            threads,
            || Survey::new(model, self.depth, keep_ot),
            |s, brick, canon, p| s.brick(brick, canon, p),
        );
        for part in parts {
            survey.merge(part);
        }
        survey
    }
}

/// What one walk of the whole canonical tree learns ([`Octree::survey`]): the totals that
/// [`crate::map::OccupancyMap::stats`] reports and the `.ot` header counts, and for the
/// `.bt` cutoff ([`cutoff_from`]) at which depths some non-leaf node
/// reduces to one side of the threshold.
#[derive(Debug)]
pub(crate) struct Survey<'a> {
    pub model: &'a SensorModel,
    pub nodes: u64,
    pub leaves: u64,
    pub occupied: u64,
    /// Bounds of the leaves, in keys (max exclusive).
    pub bmin: [i64; 3],
    pub bmax: [i64; 3],
    /// Bytes of the bricks' value arrays (capacity).
    pub values_bytes: usize,
    /// Per depth: some non-leaf node there is all known and on one side of the threshold.
    pub ml_depths: Vec<bool>,
    /// Per brick id: which of its 4³ cubes are uniform (all known, one value; bit `c`:
    /// cube `c`). With the brick's masks, that is all a `.bt` body at any cutoff needs of
    /// a brick ([`BrickCanon::write_bt_masks`]), so writing one reads no value.
    pub uniform4: Vec<u8>,
    /// While taking bricks: each brick's `uniform4` byte.
    taken: Vec<(u32, u8)>,
    /// Kept `.ot` records of every brick, when asked for: per run of bricks (in the walk's
    /// order), the records and each brick's id and end in them.
    pub ot: Option<Vec<KeptOt>>,
}

/// The `.ot` records of a run of bricks that a survey kept ([`Survey::ot`]).
#[derive(Debug, Default)]
pub(crate) struct KeptOt {
    pub bytes: Vec<u8>,
    /// Per brick, in order: its id and where its records end in `bytes`.
    pub ends: Vec<(u32, usize)>,
}

impl<'a> Survey<'a> {
    fn new(model: &'a SensorModel, depth: u32, keep_ot: bool) -> Survey<'a> {
        Survey {
            model,
            nodes: 0,
            leaves: 0,
            occupied: 0,
            bmin: [i64::MAX; 3],
            bmax: [i64::MIN; 3],
            values_bytes: 0,
            ml_depths: vec![false; depth as usize + 1],
            uniform4: Vec::new(),
            taken: Vec::new(),
            ot: keep_ot.then(|| vec![KeptOt::default()]),
        }
    }

    fn extend(&mut self, lo: [i64; 3], hi: [i64; 3]) {
        for i in 0..3 {
            self.bmin[i] = self.bmin[i].min(lo[i]);
            self.bmax[i] = self.bmax[i].max(hi[i]);
        }
    }

    fn ml_depth(&mut self, t: usize, s: Summary) {
        if let Some(h) = self.ml_depths.get_mut(t) {
            *h |= s.ml_uniform(self.model).is_some();
        }
    }

    /// A node above brick level.
    fn node(&mut self, n: &CanonNode<'_>) {
        self.nodes += 1;
        if n.leaf {
            self.leaves += 1;
            self.occupied += u64::from(self.model.is_occupied(n.summary.max));
            self.extend(n.lo, n.lo.map(|c| c + n.edge));
        } else {
            self.ml_depth(n.t as usize, n.summary);
        }
    }

    /// A stored brick, whole.
    fn brick(&mut self, brick: &Brick, canon: &mut BrickCanon, p: &PutOff) {
        // Exact summaries give the same counts as `fill`'s (a partly known cube is never
        // a leaf and never on one side of the threshold either way).
        if let Some(kept) = self.ot.as_mut().and_then(|parts| parts.last_mut()) {
            canon.fill_exact(brick);
            canon.write_ot(&mut kept.bytes);
            kept.ends.push((p.id, kept.bytes.len()));
        } else {
            canon.fill(brick);
        }
        self.values_bytes += brick.values.capacity() * 4;
        let (nodes, leaves, occupied) = canon.counts(self.model);
        self.nodes += nodes;
        self.leaves += leaves;
        self.occupied += occupied;
        let model = self.model;
        let uniform4 = (0..8).fold(0u8, |m, c| m | u8::from(uniform(canon.s4[c])) << c);
        self.taken.push((p.id, uniform4));
        let levels = canon.inner_levels(|s| s.ml_uniform(model).is_some());
        for (l, has) in levels.into_iter().enumerate() {
            if let Some(h) = self.ml_depths.get_mut(p.t as usize + l) {
                *h |= has;
            }
        }
        // The leaves below a brick cover exactly its known voxels.
        let any = brick.known.iter().fold(0u64, |a, &w| a | w);
        if any != 0 {
            let lo = p.lo;
            let z0 = brick.known.iter().position(|&w| w != 0).unwrap_or(0) as i64;
            let z1 = brick.known.iter().rposition(|&w| w != 0).unwrap_or(7) as i64;
            let (mut ys, mut xs) = (0u8, 0u8);
            for y in 0..8 {
                let row = (any >> (8 * y)) as u8;
                if row != 0 {
                    ys |= 1 << y;
                    xs |= row;
                }
            }
            let first = |m: u8| i64::from(m.trailing_zeros());
            let last = |m: u8| 7 - i64::from(m.leading_zeros());
            self.extend(
                [lo[0] + first(xs), lo[1] + first(ys), lo[2] + z0],
                [lo[0] + last(xs) + 1, lo[1] + last(ys) + 1, lo[2] + z1 + 1],
            );
        }
    }

    /// Adds another part's survey.
    fn merge(&mut self, o: Survey<'_>) {
        self.nodes += o.nodes;
        self.leaves += o.leaves;
        self.occupied += o.occupied;
        self.values_bytes += o.values_bytes;
        self.extend(o.bmin, o.bmax);
        for (h, x) in self.ml_depths.iter_mut().zip(o.ml_depths) {
            *h |= x;
        }
        for (id, u) in o.taken {
            if let Some(x) = self.uniform4.get_mut(id as usize) {
                *x = u;
            }
        }
        if let (Some(mine), Some(theirs)) = (self.ot.as_mut(), o.ot) {
            mine.extend(theirs.into_iter().filter(|k| !k.ends.is_empty()));
        }
    }
}

/// The walk above brick level of [`Octree::survey`]: nodes surveyed, bricks put off.
struct SurveyTop<'a> {
    survey: Survey<'a>,
    bricks: Vec<PutOff>,
}

impl CanonVisit for SurveyTop<'_> {
    fn node(&mut self, n: &CanonNode<'_>) -> ControlFlow<(), bool> {
        self.survey.node(n);
        ControlFlow::Continue(!n.leaf)
    }

    fn brick(
        &mut self,
        id: u32,
        _brick: &Brick,
        _canon: &mut BrickCanon,
        t: u32,
        lo: [i64; 3],
    ) -> Option<ControlFlow<()>> {
        self.bricks.push(PutOff { id, t, lo, at: 0 });
        Some(ControlFlow::Continue(()))
    }
}

/// The output of a walk that writes the canonical tree in pre-order, its bricks written
/// apart, maybe on other threads: the walk appends its own nodes' bytes to `top` and puts
/// each brick off where it reaches it ([`Self::put_off`]). Every [`WINDOW_BRICKS`] bricks,
/// and at the end ([`Self::flush`]), the bricks put off are written by `write` (on up to
/// `threads` threads, [`Octree::take_bricks`]) and everything so far goes to `sink` in
/// pre-order, each brick's bytes where the walk reached it. `write` returns a count that
/// [`Self::count`] sums.
pub(crate) struct Spliced<'a, B, K> {
    store: &'a Octree,
    threads: usize,
    write: B,
    sink: K,
    pub top: Vec<u8>,
    bricks: Vec<PutOff>,
    pub count: u64,
    /// The threads' output buffers of the last window, emptied, for the next: a fresh one
    /// per window would fault its pages in again.
    pool: Vec<(Vec<u8>, Vec<usize>)>,
}

impl<'a, B, K> Spliced<'a, B, K>
where
    B: Fn(&Brick, &mut BrickCanon, &PutOff, &mut Vec<u8>) -> u64 + Sync,
    K: FnMut(&[u8]) -> ControlFlow<()>,
{
    pub fn new(store: &'a Octree, threads: usize, write: B, sink: K) -> Self {
        Spliced {
            store,
            threads,
            write,
            sink,
            top: Vec::new(),
            bricks: Vec::new(),
            count: 0,
            pool: Vec::new(),
        }
    }

    /// Puts brick `id` (at depth `t`, lowest key `lo`) off, to be written where `top`
    /// ends now.
    pub fn put_off(&mut self, id: u32, t: u32, lo: [i64; 3]) -> ControlFlow<()> {
        self.bricks.push(PutOff {
            id,
            t,
            lo,
            at: self.top.len(),
        });
        if self.bricks.len() >= WINDOW_BRICKS {
            self.flush()?;
        }
        ControlFlow::Continue(())
    }

    /// Writes the bricks put off and hands everything so far to the sink, in order.
    pub fn flush(&mut self) -> ControlFlow<()> {
        let write = &self.write;
        let pool = &mut self.pool;
        let mut parts = self.store.take_bricks(
            &self.bricks,
            self.threads,
            || {
                let (out, ends) = pool.pop().unwrap_or_default();
                (out, ends, 0u64)
            },
            |(out, ends, count): &mut (Vec<u8>, Vec<usize>, u64), brick, canon, p| {
                *count += write(brick, canon, p, out);
                ends.push(out.len());
            },
        );
        let (mut at, mut bricks) = (0, self.bricks.iter());
        let mut sunk = ControlFlow::Continue(());
        'parts: for (out, ends, count) in &parts {
            self.count += count;
            let mut start = 0;
            for (&end, p) in ends.iter().zip(&mut bricks) {
                sunk = (self.sink)(&self.top[at..p.at]);
                if sunk.is_break() {
                    break 'parts;
                }
                sunk = (self.sink)(&out[start..end]);
                if sunk.is_break() {
                    break 'parts;
                }
                (at, start) = (p.at, end);
            }
        }
        for (mut out, mut ends, _) in parts.drain(..) {
            out.clear();
            ends.clear();
            self.pool.push((out, ends));
        }
        sunk?;
        (self.sink)(&self.top[at..])?;
        self.top.clear();
        self.bricks.clear();
        ControlFlow::Continue(())
    }
}

/// The `.bt` cutoff: the shallowest depth at which OctoMap's `writeBinary` prunes after
/// `toMaxLikelihood`, from the depths that hold a non-leaf node reducing to one side of the
/// threshold ([`MapSurvey`] finds them).
///
/// OctoMap's `prune()` works from depth 15 up to depth 1, one level per pass, and stops at
/// the first level where the pass pruned nothing. A pass at depth t prunes exactly the
/// non-leaf nodes at t whose whole subtree reduces to one side of the threshold (when all
/// deeper passes ran). So such nodes are pruned only at depths from the returned cutoff down.
pub(crate) fn cutoff_from(has: &[bool], d: u32) -> u32 {
    for t in (1..d).rev() {
        if !has.get(t as usize).copied().unwrap_or(false) {
            return t;
        }
    }
    1
}
