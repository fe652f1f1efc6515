//! A tf buffer: the transforms of `/tf`, `/tf_static` (and an odometry topic), looked up
//! between two frames at a time, in f64.

use std::collections::{BTreeSet, HashMap};
use std::fmt::Write as _;
use std::sync::Arc;

use super::msg::{Header, Transform};

/// A rigid transform `p_parent = rotate(q, p_child) + t`, f64; `q` is (w, x, y, z).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Iso {
    pub(crate) t: [f64; 3],
    pub(crate) q: [f64; 4],
}

fn quat_mul(a: [f64; 4], b: [f64; 4]) -> [f64; 4] {
    let [aw, ax, ay, az] = a;
    let [bw, bx, by, bz] = b;
    [
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ]
}

fn quat_rotate(q: [f64; 4], v: [f64; 3]) -> [f64; 3] {
    let [_, x, y, z] = quat_mul(
        quat_mul(q, [0.0, v[0], v[1], v[2]]),
        [q[0], -q[1], -q[2], -q[3]],
    );
    [x, y, z]
}

fn dot4(a: [f64; 4], b: [f64; 4]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3]
}

/// `q / |q|`, or `None` for a zero or non-finite quaternion.
fn normalized(q: [f64; 4]) -> Option<[f64; 4]> {
    let n = dot4(q, q).sqrt();
    (n.is_finite() && n > 0.0 && q.iter().all(|c| c.is_finite())).then(|| q.map(|c| c / n))
}

/// Spherical linear interpolation from `a` (s = 0) to `b` (s = 1) along the shorter arc;
/// unit quaternions in, a unit quaternion out.
pub(crate) fn slerp(a: [f64; 4], b: [f64; 4], s: f64) -> [f64; 4] {
    let mut d = dot4(a, b);
    let b = if d < 0.0 {
        d = -d;
        b.map(|c| -c)
    } else {
        b
    };
    let (wa, wb) = if d > 1.0 - 1e-12 {
        // Nearly the same rotation: the chord is the arc.
        (1.0 - s, s)
    } else {
        let theta = d.acos();
        let sin = theta.sin();
        (((1.0 - s) * theta).sin() / sin, (s * theta).sin() / sin)
    };
    let q = [0, 1, 2, 3].map(|k| wa * a[k] + wb * b[k]);
    normalized(q).unwrap_or(a)
}

impl Iso {
    pub(crate) const IDENTITY: Iso = Iso {
        t: [0.0; 3],
        q: [1.0, 0.0, 0.0, 0.0],
    };

    /// `self * other`: first `other`, then `self`.
    pub(crate) fn compose(&self, other: &Iso) -> Iso {
        let r = quat_rotate(self.q, other.t);
        Iso {
            t: [r[0] + self.t[0], r[1] + self.t[1], r[2] + self.t[2]],
            q: quat_mul(self.q, other.q),
        }
    }

    pub(crate) fn inverse(&self) -> Iso {
        let qi = [self.q[0], -self.q[1], -self.q[2], -self.q[3]];
        let r = quat_rotate(qi, self.t);
        Iso {
            t: [-r[0], -r[1], -r[2]],
            q: qi,
        }
    }

    /// Linear translation and slerp rotation between `a` (s = 0) and `b` (s = 1).
    pub(crate) fn interpolate(a: &Iso, b: &Iso, s: f64) -> Iso {
        Iso {
            t: [0, 1, 2].map(|k| a.t[k] + (b.t[k] - a.t[k]) * s),
            q: slerp(a.q, b.q, s),
        }
    }

    #[cfg(test)]
    pub(crate) fn apply(&self, p: [f64; 3]) -> [f64; 3] {
        let r = quat_rotate(self.q, p);
        [r[0] + self.t[0], r[1] + self.t[1], r[2] + self.t[2]]
    }
}

/// Where a transform came from, for messages: "message 3 on /tf".
#[derive(Debug, Clone)]
pub(crate) struct Origin {
    pub(crate) topic: Arc<str>,
    pub(crate) index: u64,
}

impl std::fmt::Display for Origin {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "message {} on {}", self.index, self.topic)
    }
}

#[derive(Debug, Clone)]
struct Sample {
    stamp_ns: i64,
    /// As received; checked (finite, non-zero quaternion) when used.
    iso: Iso,
    origin: Origin,
}

#[derive(Debug)]
enum Link {
    Static(Sample),
    /// Sorted by stamp.
    Dynamic(Vec<Sample>),
}

#[derive(Debug)]
struct Edge {
    parent: String,
    link: Link,
}

/// Whether a transform holds at all times (`/tf_static`) or at its stamp (`/tf`, odometry).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Kind {
    Static,
    Dynamic,
}

/// The tf tree: one edge per child frame, to its parent.
#[derive(Debug, Default)]
pub(crate) struct TfBuffer {
    edges: HashMap<String, Edge>,
}

/// Seconds with nanosecond digits.
fn secs(ns: i64) -> String {
    let sign = if ns < 0 { "-" } else { "" };
    let a = ns.unsigned_abs();
    format!("{sign}{}.{:09} s", a / 1_000_000_000, a % 1_000_000_000)
}

impl TfBuffer {
    /// Adds the transform `parent <- child` (it maps child coordinates into the parent).
    ///
    /// # Errors
    /// Why it was not added (it is counted as a skipped transform): empty frame ids, a frame
    /// that is its own parent, a child that already has another parent, or a dynamic sample
    /// for a static link (or the reverse).
    pub(crate) fn insert(
        &mut self,
        parent: &str,
        child: &str,
        iso: Iso,
        stamp_ns: i64,
        kind: Kind,
        origin: Origin,
    ) -> Result<(), String> {
        if parent.is_empty() || child.is_empty() {
            return Err(format!(
                "transform {parent:?} <- {child:?} has an empty frame id"
            ));
        }
        if parent == child {
            return Err(format!(
                "transform {parent:?} <- {child:?} links a frame to itself"
            ));
        }
        let sample = Sample {
            stamp_ns,
            iso,
            origin,
        };
        match self.edges.get_mut(child) {
            None => {
                let link = match kind {
                    Kind::Static => Link::Static(sample),
                    Kind::Dynamic => Link::Dynamic(vec![sample]),
                };
                self.edges.insert(
                    child.to_owned(),
                    Edge {
                        parent: parent.to_owned(),
                        link,
                    },
                );
                Ok(())
            }
            Some(edge) if edge.parent != parent => Err(format!(
                "frame {child:?} already has parent {:?}, not {parent:?}",
                edge.parent
            )),
            Some(edge) => match (&mut edge.link, kind) {
                (Link::Static(s), Kind::Static) => {
                    *s = sample;
                    Ok(())
                }
                (Link::Dynamic(v), Kind::Dynamic) => {
                    // Sorted by stamp; of equal stamps the last one inserted wins. Samples
                    // mostly come in stamp order, so this is mostly a push.
                    let i = v.partition_point(|s| s.stamp_ns <= stamp_ns);
                    match i.checked_sub(1).and_then(|j| v.get_mut(j)) {
                        Some(last) if last.stamp_ns == stamp_ns => *last = sample,
                        _ => v.insert(i, sample),
                    }
                    Ok(())
                }
                _ => Err(format!(
                    "transform {parent:?} <- {child:?} is both static and dynamic"
                )),
            },
        }
    }

    /// Adds a ROS transform (`header.frame_id <- child`, at `header.stamp`), as
    /// [`TfBuffer::insert`].
    pub(crate) fn insert_ros(
        &mut self,
        header: &Header,
        child: &str,
        t: &Transform,
        kind: Kind,
        origin: &Origin,
    ) -> Result<(), String> {
        let r = t.rotation;
        let iso = Iso {
            t: [t.translation.x, t.translation.y, t.translation.z],
            q: [r.w, r.x, r.y, r.z],
        };
        let stamp = header.stamp.as_nanos();
        self.insert(&header.frame_id, child, iso, stamp, kind, origin.clone())
    }

    /// Drops the dynamic samples older than `cache_ns` before their link's newest one, as
    /// tf2's buffer forgets what is older than its cache time.
    pub(crate) fn prune(&mut self, cache_ns: i64) {
        for edge in self.edges.values_mut() {
            if let Link::Dynamic(v) = &mut edge.link {
                if let Some(newest) = v.last().map(|s| s.stamp_ns) {
                    let keep_from = newest.saturating_sub(cache_ns);
                    let old = v.partition_point(|s| s.stamp_ns < keep_from);
                    v.drain(..old);
                }
            }
        }
    }

    pub(crate) fn is_empty(&self) -> bool {
        self.edges.is_empty()
    }

    /// Whether `frame` appears in the tree, as a parent or a child.
    pub(crate) fn knows(&self, frame: &str) -> bool {
        self.edges.contains_key(frame) || self.edges.values().any(|e| e.parent == frame)
    }

    /// The frames that are a parent and nobody's child, sorted.
    pub(crate) fn roots(&self) -> Vec<String> {
        let roots: BTreeSet<&str> = self
            .edges
            .values()
            .map(|e| e.parent.as_str())
            .filter(|p| !self.edges.contains_key(*p))
            .collect();
        roots.into_iter().map(str::to_owned).collect()
    }

    /// The edge's transform at `stamp_ns`: a static one as it is; a dynamic one exact at a
    /// sample's stamp, else interpolated between the two samples around the stamp.
    fn link_at(&self, child: &str, edge: &Edge, stamp_ns: i64) -> Result<Iso, String> {
        let name = || format!("link {:?} <- {child:?}", edge.parent);
        let checked = |s: &Sample| -> Result<Iso, String> {
            let bad = !s.iso.t.iter().all(|c| c.is_finite());
            match normalized(s.iso.q) {
                Some(q) if !bad => Ok(Iso { t: s.iso.t, q }),
                _ => Err(format!(
                    "{}: {} has a non-finite translation or a non-finite or zero quaternion \
                     {:?} (w, x, y, z)",
                    name(),
                    s.origin,
                    s.iso.q
                )),
            }
        };
        match &edge.link {
            Link::Static(s) => checked(s),
            Link::Dynamic(v) => {
                let i = v.partition_point(|s| s.stamp_ns < stamp_ns);
                if let Some(s) = v.get(i).filter(|s| s.stamp_ns == stamp_ns) {
                    return checked(s);
                }
                let (Some(a), Some(b)) = (i.checked_sub(1).and_then(|j| v.get(j)), v.get(i)) else {
                    let (first, last) = match (v.first(), v.last()) {
                        (Some(f), Some(l)) => (f.stamp_ns, l.stamp_ns),
                        _ => (0, 0),
                    };
                    return Err(format!(
                        "{}: stamp {} is outside the dynamic transforms' range [{}, {}] \
                         ({} samples); tf is not extrapolated",
                        name(),
                        secs(stamp_ns),
                        secs(first),
                        secs(last),
                        v.len()
                    ));
                };
                let (ta, tb) = (checked(a)?, checked(b)?);
                #[allow(clippy::cast_precision_loss)]
                let s = (stamp_ns - a.stamp_ns) as f64 / (b.stamp_ns - a.stamp_ns) as f64;
                Ok(Iso::interpolate(&ta, &tb, s))
            }
        }
    }

    /// The frames from `frame` up to its root, both included.
    ///
    /// # Errors
    /// A tf loop, naming its frames.
    fn chain<'a>(&'a self, frame: &'a str) -> Result<Vec<&'a str>, String> {
        let mut path = vec![frame];
        let mut current = frame;
        while let Some(edge) = self.edges.get(current) {
            let parent = edge.parent.as_str();
            if path.contains(&parent) {
                let mut text = String::new();
                for f in &path {
                    let _ = write!(text, "{f:?} -> ");
                }
                let _ = write!(text, "{parent:?}");
                return Err(format!("tf loop: {text}"));
            }
            path.push(parent);
            current = parent;
        }
        Ok(path)
    }

    /// `T_top_bottom` at `stamp_ns` along a chain `[bottom, .., top]`.
    fn along(&self, chain: &[&str], stamp_ns: i64) -> Result<Iso, String> {
        let mut acc = Iso::IDENTITY;
        for child in chain.iter().take(chain.len().saturating_sub(1)) {
            let Some(edge) = self.edges.get(*child) else {
                return Err(format!("frame {child:?} has no parent"));
            };
            acc = self.link_at(child, edge, stamp_ns)?.compose(&acc);
        }
        Ok(acc)
    }

    /// tf2's "latest common time" of the links between `target` and `source`: the oldest of
    /// the newest samples of the dynamic links on their two chains up to the root; `None`
    /// when a frame is not in the tree, or the chains hold no dynamic link (any time will
    /// do then: `Some(0)` is not needed).
    pub(crate) fn latest_common(&self, target: &str, source: &str) -> Option<i64> {
        let mut oldest: Option<i64> = None;
        for frame in [target, source] {
            for child in self.chain(frame).ok()? {
                if let Some(Edge {
                    link: Link::Dynamic(v),
                    ..
                }) = self.edges.get(child)
                {
                    let newest = v.last()?.stamp_ns;
                    oldest = Some(oldest.map_or(newest, |o| o.min(newest)));
                }
            }
        }
        oldest
    }

    /// `T_target_source` at `stamp_ns`: maps `source` coordinates into `target`, through
    /// their nearest common ancestor (only the links below it are looked up).
    ///
    /// # Errors
    /// Why there is no transform: a frame not in the tree, frames in different trees, a
    /// stamp outside a dynamic link's samples, a non-finite or zero quaternion, a loop.
    pub(crate) fn lookup(&self, target: &str, source: &str, stamp_ns: i64) -> Result<Iso, String> {
        for f in [source, target] {
            if !self.knows(f) {
                return Err(format!("frame {f:?} is not in the tf tree"));
            }
        }
        let up_s = self.chain(source)?;
        let up_t = self.chain(target)?;
        let Some((i_t, i_s)) = up_t
            .iter()
            .enumerate()
            .find_map(|(i, f)| up_s.iter().position(|g| g == f).map(|j| (i, j)))
        else {
            let (root_s, root_t) = (up_s.last().copied(), up_t.last().copied());
            return Err(format!(
                "no tf path from {source:?} to {target:?}: their roots are {:?} and {:?}",
                root_s.unwrap_or(source),
                root_t.unwrap_or(target)
            ));
        };
        let t_anc_source = self.along(up_s.get(..=i_s).unwrap_or_default(), stamp_ns)?;
        let t_anc_target = self.along(up_t.get(..=i_t).unwrap_or_default(), stamp_ns)?;
        Ok(t_anc_target.inverse().compose(&t_anc_source))
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn origin(i: u64) -> Origin {
        Origin {
            topic: Arc::from("/tf"),
            index: i,
        }
    }

    fn yaw(deg: f64) -> [f64; 4] {
        let h = deg.to_radians() / 2.0;
        [h.cos(), 0.0, 0.0, h.sin()]
    }

    fn close(a: [f64; 3], b: [f64; 3]) -> bool {
        (0..3).all(|k| (a[k] - b[k]).abs() < 1e-12)
    }

    #[test]
    fn a_sample_is_88_bytes() {
        // The module docs' memory figure: stamp, translation, quaternion, origin.
        assert_eq!(std::mem::size_of::<Sample>(), 88);
    }

    #[test]
    fn slerp_follows_the_arc_and_the_shorter_way() {
        let a = yaw(10.0);
        let b = yaw(70.0);
        for s in [0.0, 0.25, 0.5, 1.0] {
            let q = slerp(a, b, s);
            let want = yaw(10.0 + 60.0 * s);
            assert!((dot4(q, want).abs() - 1.0).abs() < 1e-14, "{s}: {q:?}");
        }
        assert_eq!(slerp(a, b, 0.0), a);
        // -b is the same rotation: the shorter arc is still 10° -> 70°.
        let q = slerp(a, b.map(|c| -c), 0.5);
        assert!((dot4(q, yaw(40.0)).abs() - 1.0).abs() < 1e-14);
        // Nearly equal rotations.
        let q = slerp(a, yaw(10.0 + 1e-9), 0.5);
        assert!((dot4(q, a) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn compose_and_inverse() {
        let a = Iso {
            t: [1.0, 2.0, 3.0],
            q: yaw(90.0),
        };
        let p = a.apply([1.0, 0.0, 0.0]);
        assert!(close(p, [1.0, 3.0, 3.0]), "{p:?}");
        let id = a.compose(&a.inverse());
        assert!(close(id.t, [0.0; 3]));
        let b = Iso {
            t: [0.5, 0.0, -1.0],
            q: yaw(-30.0),
        };
        let p = [0.3, -0.2, 0.9];
        assert!(close(a.compose(&b).apply(p), a.apply(b.apply(p))));
    }

    /// odom <- base_link (dynamic, yaw and x moving), base_link <- lidar (static).
    fn robot() -> TfBuffer {
        let mut tf = TfBuffer::default();
        let mount = Iso {
            t: [0.2, 0.0, 0.5],
            q: yaw(30.0),
        };
        tf.insert("base_link", "lidar", mount, 0, Kind::Static, origin(0))
            .unwrap();
        for (i, (ns, x, deg)) in [(2_000, 2.0, 20.0), (1_000, 1.0, 0.0), (3_000, 3.0, 40.0)]
            .into_iter()
            .enumerate()
        {
            let iso = Iso {
                t: [x, 0.0, 0.0],
                q: yaw(deg),
            };
            tf.insert(
                "odom",
                "base_link",
                iso,
                ns,
                Kind::Dynamic,
                origin(i as u64 + 1),
            )
            .unwrap();
        }
        tf
    }

    #[test]
    fn chain_interpolates_between_the_nearest_samples() {
        let tf = robot();
        assert_eq!(tf.roots(), ["odom"]);
        let mount = Iso {
            t: [0.2, 0.0, 0.5],
            q: yaw(30.0),
        };
        // Exactly at a sample.
        let t = tf.lookup("odom", "lidar", 2_000).unwrap();
        let want = Iso {
            t: [2.0, 0.0, 0.0],
            q: yaw(20.0),
        }
        .compose(&mount);
        assert!(close(t.t, want.t) && (dot4(t.q, want.q) - 1.0).abs() < 1e-14);
        // A quarter of the way from 2000 to 3000 ns: x 2.25, yaw 25°.
        let t = tf.lookup("odom", "lidar", 2_250).unwrap();
        let want = Iso {
            t: [2.25, 0.0, 0.0],
            q: yaw(25.0),
        }
        .compose(&mount);
        assert!(close(t.t, want.t), "{t:?} {want:?}");
        assert!((dot4(t.q, want.q) - 1.0).abs() < 1e-14);
        // The reverse direction is the inverse.
        let back = tf.lookup("lidar", "odom", 2_250).unwrap();
        assert!(close(back.compose(&t).t, [0.0; 3]));
        // Between two children of one frame.
        let t = tf.lookup("base_link", "lidar", 123).unwrap();
        assert!(close(t.t, mount.t));
    }

    #[test]
    fn lookups_that_fail_say_why() {
        let tf = robot();
        let err = |target: &str, source: &str, ns: i64| tf.lookup(target, source, ns).unwrap_err();
        let e = err("odom", "lidar", 999);
        assert!(e.contains("outside the dynamic transforms' range"), "{e}");
        let e = err("odom", "lidar", 3_001);
        assert!(e.contains("0.000003000 s"), "{e}");
        let e = err("map", "lidar", 2_000);
        assert!(e.contains("\"map\" is not in the tf tree"), "{e}");

        // A second tree.
        let mut tf = robot();
        tf.insert("world", "gps", Iso::IDENTITY, 0, Kind::Static, origin(9))
            .unwrap();
        let e = tf.lookup("world", "lidar", 2_000).unwrap_err();
        assert!(e.contains("their roots are \"odom\" and \"world\""), "{e}");
        assert_eq!(tf.roots(), ["odom", "world"]);
    }

    #[test]
    fn nan_quaternions_and_loops_are_reported_not_followed() {
        let mut tf = TfBuffer::default();
        let nan = Iso {
            t: [0.0; 3],
            q: [f64::NAN, 0.0, 0.0, 0.0],
        };
        tf.insert("odom", "base_link", nan, 5, Kind::Dynamic, origin(7))
            .unwrap();
        let zero = Iso {
            t: [0.0; 3],
            q: [0.0; 4],
        };
        tf.insert("base_link", "lidar", zero, 0, Kind::Static, origin(8))
            .unwrap();
        let e = tf.lookup("odom", "lidar", 5).unwrap_err();
        assert!(
            e.contains("message 8 on /tf") && e.contains("zero quaternion"),
            "{e}"
        );

        let mut tf = TfBuffer::default();
        tf.insert("a", "b", Iso::IDENTITY, 0, Kind::Static, origin(0))
            .unwrap();
        tf.insert("b", "c", Iso::IDENTITY, 0, Kind::Static, origin(1))
            .unwrap();
        tf.insert("c", "a", Iso::IDENTITY, 0, Kind::Static, origin(2))
            .unwrap();
        tf.insert("c", "lidar", Iso::IDENTITY, 0, Kind::Static, origin(3))
            .unwrap();
        assert!(tf.roots().is_empty());
        let e = tf.lookup("a", "lidar", 0).unwrap_err();
        assert!(
            e.starts_with("tf loop: \"lidar\" -> \"c\" -> \"b\" -> \"a\" -> \"c\""),
            "{e}"
        );

        // Conflicting parents and self links are refused when read.
        let e = tf
            .insert("x", "b", Iso::IDENTITY, 0, Kind::Static, origin(4))
            .unwrap_err();
        assert!(e.contains("already has parent \"a\""), "{e}");
        assert!(tf
            .insert("q", "q", Iso::IDENTITY, 0, Kind::Static, origin(5))
            .is_err());
        assert!(tf
            .insert("a", "b", Iso::IDENTITY, 0, Kind::Dynamic, origin(6))
            .unwrap_err()
            .contains("both static and dynamic"));
    }
}
