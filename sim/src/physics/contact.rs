//! Object contact (`resolve_collisions`): bounding boxes, tree-against-tree broad
//! phase, point-in-voxel narrow phase and penalty forces, which are then held
//! constant for the substep. The same traversal counts a robot's non-adjacent
//! self-overlaps for the instability test.

use crate::bbtree::{Aabb, Node};
use crate::model::{Model, ObjectModel};
use crate::state::PointState;
use crate::voxel::{Voxel, BL, BR, E_BOT, E_LEFT, E_RIGHT, E_TOP, TL, TR};

/// Object–object penalty stiffness (EvoGym `3e5 * 7`).
const OBJECT_PENALTY: f64 = 300000.0 * 7.0;
/// Penetration added to every detected contact.
const BASE_PENETRATION: f64 = 0.005;
/// Normal damping on the true velocity.
const CONTACT_DAMPING: f64 = 140.0;
/// Tangential friction multiplier (EvoGym `150 * 8`).
const FRICTION: f64 = 150.0 * 8.0;
/// Dynamic friction coefficient.
const DYNAMIC_FRICTION: f64 = 0.2;
/// Determinant below which two edges count as parallel (not intersecting).
const PARALLEL_DET: f64 = 0.0001;

/// Bounding boxes of every tree node of every object.
#[derive(Clone, Debug)]
pub(crate) struct TreeBoxes {
    pub per_object: Vec<Vec<Aabb>>,
    /// Corner coordinates of every leaf voxel, (x, y) for TL, TR, BR, BL.
    pub corners: Vec<Vec<[f64; 8]>>,
    /// Static facts about each pair of surface voxels of small objects.
    pub self_pairs: Vec<Option<SelfPairTable>>,
}

/// For a pair of surface voxels (A, B) of one object: which corners of A are not
/// corners of B (bit k = corner k, order TL, TR, BR, BL), the same for B, and
/// whether the two are 8-adjacent in the grid (then they never count as an
/// overlap for the instability test).
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct PairFacts {
    a_not_in_b: u8,
    b_not_in_a: u8,
    adjacent: bool,
}

/// [`PairFacts`] for every ordered leaf pair `(la, lb)`, `la < lb`, at `la * n + lb`.
#[derive(Clone, Debug)]
pub(crate) struct SelfPairTable {
    n: usize,
    facts: Vec<PairFacts>,
}

impl SelfPairTable {
    fn new(o: &ObjectModel) -> SelfPairTable {
        let n = o.surface.len();
        let w = o.grid_width;
        let mut facts = vec![PairFacts::default(); n * n];
        let not_in = |a: &Voxel, b: &Voxel| {
            (0..4)
                .filter(|&k| !b.points.contains(&a.points[k]))
                .fold(0u8, |m, k| m | (1 << k))
        };
        for la in 0..n {
            for lb in la + 1..n {
                let (va, vb) = (&o.voxels[o.surface[la]], &o.voxels[o.surface[lb]]);
                let (c1, r1) = ((va.grid_index % w) as i64, (va.grid_index / w) as i64);
                let (c2, r2) = ((vb.grid_index % w) as i64, (vb.grid_index / w) as i64);
                facts[la * n + lb] = PairFacts {
                    a_not_in_b: not_in(va, vb),
                    b_not_in_a: not_in(vb, va),
                    adjacent: (c1 - c2).abs() < 2 && (r1 - r2).abs() < 2,
                };
            }
        }
        SelfPairTable { n, facts }
    }
}

impl TreeBoxes {
    pub fn new(model: &Model, x: &[f64], y: &[f64]) -> TreeBoxes {
        let mut t = TreeBoxes {
            per_object: model
                .objects
                .iter()
                .map(|o| {
                    vec![
                        Aabb {
                            min_x: 0.0,
                            min_y: 0.0,
                            max_x: 0.0,
                            max_y: 0.0
                        };
                        o.tree.nodes.len()
                    ]
                })
                .collect(),
            corners: model
                .objects
                .iter()
                .map(|o| vec![[0.0; 8]; o.surface.len()])
                .collect(),
            self_pairs: model
                .objects
                .iter()
                .map(|o| {
                    (o.surface.len() <= FAST_SELF_PAIR_MAX_VOXELS).then(|| SelfPairTable::new(o))
                })
                .collect(),
        };
        for (i, o) in model.objects.iter().enumerate() {
            t.recompute(i, o, x, y);
        }
        t
    }

    /// Bottom-up recomputation (children precede parents in node order).
    #[inline]
    pub fn recompute(&mut self, index: usize, o: &ObjectModel, x: &[f64], y: &[f64]) {
        let boxes = &mut self.per_object[index];
        let corners = &mut self.corners[index];
        for (n, node) in o.tree.nodes.iter().enumerate() {
            boxes[n] = match *node {
                Node::Leaf(v) => {
                    let p = o.voxels[v].points;
                    corners[n] = [
                        x[p[TL]], y[p[TL]], x[p[TR]], y[p[TR]], x[p[BR]], y[p[BR]], x[p[BL]],
                        y[p[BL]],
                    ];
                    Aabb::of_voxel(&o.voxels[v], x, y)
                }
                Node::Inner(a, b) => boxes[a].union(&boxes[b]),
            };
        }
    }
}

/// Computes the frozen contact forces into (cx, cy) and returns whether any robot
/// overlaps itself too much (the instability flag).
#[inline(always)]
pub(crate) fn resolve_contacts(
    model: &Model,
    p: &PointState,
    boxes: &mut TreeBoxes,
    cx: &mut [f64],
    cy: &mut [f64],
) -> bool {
    for (i, o) in model.objects.iter().enumerate() {
        if o.moves {
            boxes.recompute(i, o, &p.x, &p.y);
        }
    }
    // Forces on points that never move are never read; only moving points'
    // accumulators need clearing.
    for o in model.objects.iter().filter(|o| o.moves) {
        cx[o.points.clone()].fill(0.0);
        cy[o.points.clone()].fill(0.0);
    }
    let mut pass = ContactPass {
        model,
        p,
        cx,
        cy,
        boxes,
    };
    let mut unstable = false;
    let n = model.objects.len();
    for i in 0..n {
        for j in i..n {
            let (oi, oj) = (&model.objects[i], &model.objects[j]);
            let self_count = i == j && oi.is_robot;
            // Forces only reach the two objects' points; if neither can move and
            // nothing is counted, the pair cannot change the result.
            if !(oi.moves || oj.moves || self_count) {
                continue;
            }
            // Fast path for a self pair: if no point of any overlapping voxel pair
            // lies in the other voxel, the pair adds no force and the traversal
            // order cannot matter; only the overlap count is needed.
            let fast = match &pass.boxes.self_pairs[i] {
                Some(table) if i == j => pass.self_pair_without_contact(i, table),
                _ => None,
            };
            let count = match fast {
                Some(c) => c,
                None => {
                    let mut count = 0usize;
                    pass.traverse(
                        i,
                        oi.tree.root(),
                        j,
                        oj.tree.root(),
                        self_count.then_some(&mut count),
                    );
                    count
                }
            };
            if self_count && count as f64 > oi.surface.len() as f64 {
                unstable = true;
            }
        }
    }
    unstable
}

/// Largest surface for which a self pair is screened pair by pair (O(n²) box
/// tests) before the ordered traversal.
const FAST_SELF_PAIR_MAX_VOXELS: usize = 64;

struct ContactPass<'a> {
    model: &'a Model,
    p: &'a PointState,
    cx: &'a mut [f64],
    cy: &'a mut [f64],
    boxes: &'a TreeBoxes,
}

impl ContactPass<'_> {
    fn traverse(
        &mut self,
        oa: usize,
        na: usize,
        ob: usize,
        nb: usize,
        mut count: Option<&mut usize>,
    ) {
        let ba = self.boxes.per_object[oa][na];
        let bb = self.boxes.per_object[ob][nb];
        if !ba.overlaps(&bb) {
            return;
        }
        let (ta, tb) = (
            &self.model.objects[oa].tree.nodes,
            &self.model.objects[ob].tree.nodes,
        );
        match (ta[na], tb[nb]) {
            (Node::Leaf(va), Node::Leaf(vb)) => {
                let (obj_a, obj_b) = (&self.model.objects[oa], &self.model.objects[ob]);
                let (xa, xb) = (&obj_a.voxels[va], &obj_b.voxels[vb]);
                self.voxel_contact(xa, xb);
                self.voxel_contact(xb, xa);
                if let Some(c) = count.as_deref_mut() {
                    if xa.grid_index != xb.grid_index {
                        let w = obj_a.grid_width;
                        let (c1, r1) = ((xa.grid_index % w) as i64, (xa.grid_index / w) as i64);
                        let (c2, r2) = ((xb.grid_index % w) as i64, (xb.grid_index / w) as i64);
                        if !((c1 - c2).abs() < 2 && (r1 - r2).abs() < 2) {
                            *c += 1;
                        }
                    }
                }
            }
            (Node::Leaf(_), Node::Inner(b1, b2)) => {
                self.traverse(oa, na, ob, b1, count.as_deref_mut());
                self.traverse(oa, na, ob, b2, count);
            }
            (Node::Inner(a1, a2), Node::Leaf(_)) => {
                self.traverse(oa, a1, ob, nb, count.as_deref_mut());
                self.traverse(oa, a2, ob, nb, count);
            }
            (Node::Inner(a1, a2), Node::Inner(b1, b2)) => {
                if ba.area() < bb.area() {
                    self.traverse(oa, na, ob, b1, count.as_deref_mut());
                    self.traverse(oa, na, ob, b2, count);
                } else {
                    self.traverse(oa, a1, ob, nb, count.as_deref_mut());
                    self.traverse(oa, a2, ob, nb, count);
                }
            }
        }
    }

    /// For object `o` against itself: `Some(count of non-adjacent overlapping
    /// ordered pairs)` if no point-in-voxel test of any overlapping pair passes,
    /// `None` if one does (the caller then runs the exact, ordered traversal).
    /// Runs the same inside tests as the traversal, on the corner coordinates
    /// gathered with the boxes.
    #[inline(always)]
    fn self_pair_without_contact(&self, o: usize, table: &SelfPairTable) -> Option<usize> {
        let boxes = &self.boxes.per_object[o];
        let corners = &self.boxes.corners[o];
        let n = table.n;
        let mut count = 0;
        // The first n tree nodes are the leaves, in surface order.
        for la in 0..n {
            let ba = boxes[la];
            for lb in la + 1..n {
                if !ba.overlaps(&boxes[lb]) {
                    continue;
                }
                let f = table.facts[la * n + lb];
                let (ca, cb) = (&corners[la], &corners[lb]);
                if any_corner_inside(ca, f.a_not_in_b, cb)
                    || any_corner_inside(cb, f.b_not_in_a, ca)
                {
                    return None;
                }
                if !f.adjacent {
                    // Reached as (A, B) and as (B, A) by the traversal.
                    count += 2;
                }
            }
        }
        Some(count)
    }

    /// `resolve_boxel_collisions(main, reference)`.
    #[inline]
    fn voxel_contact(&mut self, main: &Voxel, reference: &Voxel) {
        for &pt in &main.points {
            if reference.points.contains(&pt) {
                continue;
            }
            if self.point_in_voxel(pt, reference) {
                self.resolve_point(pt, main, reference);
            }
        }
    }

    /// Inclusive point-in-quad test, the quad split along its TL–BR diagonal.
    #[inline]
    fn point_in_voxel(&self, pt: usize, v: &Voxel) -> bool {
        let (x, y) = (&self.p.x[..], &self.p.y[..]);
        let q = v.points;
        debug_assert!(pt < x.len() && q.iter().all(|&i| i < x.len()) && x.len() == y.len());
        // SAFETY: voxel corners and `pt` (a voxel corner too) are validated point
        // indices (`Simulator::from_model`).
        let at = |i: usize| unsafe { (*x.get_unchecked(i), *y.get_unchecked(i)) };
        let (px, py) = at(pt);
        let ((x0, y0), (x1, y1), (x2, y2), (x3, y3)) = (at(q[TL]), at(q[TR]), at(q[BL]), at(q[BR]));
        point_in_quad(px, py, [x0, y0, x1, y1, x3, y3, x2, y2])
    }

    /// Segment intersection of springs e1 and e2 (inclusive ends).
    #[inline]
    fn intersecting(&self, e1: usize, e2: usize) -> bool {
        let (x, y) = (&self.p.x, &self.p.y);
        let m = self.model;
        let (a1, b1, a2, b2) = (
            m.spring_a[e1],
            m.spring_b[e1],
            m.spring_a[e2],
            m.spring_b[e2],
        );
        let (d1x, d1y) = (x[b1] - x[a1], y[b1] - y[a1]);
        let (d2x, d2y) = (x[b2] - x[a2], y[b2] - y[a2]);
        let det = -d1x * d2y + d2x * d1y;
        if det.abs() < PARALLEL_DET {
            return false;
        }
        let rx = x[a2] - x[a1];
        let ry = y[a2] - y[a1];
        let t = (-d2y * rx + d2x * ry) / det;
        let s = (-d1y * rx + d1x * ry) / det;
        (0.0..=1.0).contains(&t) && (0.0..=1.0).contains(&s)
    }

    /// Distance from point `pt` to the infinite line through spring `e`.
    #[inline]
    fn distance_to_line(&self, pt: usize, e: usize) -> f64 {
        let (x, y) = (&self.p.x, &self.p.y);
        let (a, b) = (self.model.spring_a[e], self.model.spring_b[e]);
        let (bx, by) = (x[b] - x[a], y[b] - y[a]);
        let len = (bx * bx + by * by).sqrt();
        if len < 0.000001 {
            return 1000.0;
        }
        let (sx, sy) = (x[pt] - x[a], y[pt] - y[a]);
        (bx * sy - sx * by).abs() / len
    }

    /// `resolve_point_boxel_collisions`: push `pt` out of `reference` through the
    /// nearest crossed surface edge.
    fn resolve_point(&mut self, pt: usize, main: &Voxel, reference: &Voxel) {
        let mut main_edges = [0usize; 8];
        let mut n_main = 0;
        let corners = [
            (TL, E_TOP, E_LEFT),
            (TR, E_TOP, E_RIGHT),
            (BL, E_BOT, E_LEFT),
            (BR, E_BOT, E_RIGHT),
        ];
        for (corner, e1, e2) in corners {
            if pt == main.points[corner] {
                main_edges[n_main] = main.edges[e1];
                main_edges[n_main + 1] = main.edges[e2];
                n_main += 2;
            }
        }
        let mut best: Option<(usize, f64)> = None;
        for &re in &reference.edges {
            if !self.model.on_surface[re] {
                continue;
            }
            if !main_edges[..n_main]
                .iter()
                .any(|&me| self.intersecting(me, re))
            {
                continue;
            }
            let score = self.distance_to_line(pt, re);
            // Strictly smaller replaces: the first of equal scores wins.
            if best.is_none_or(|(_, s)| score < s) {
                best = Some((re, score));
            }
        }
        let Some((edge, dist)) = best else { return };
        let (x, y) = (&self.p.x, &self.p.y);
        let (a, b) = (self.model.spring_a[edge], self.model.spring_b[edge]);
        // Edge::get_normal: normalize(R90(b - a)); EvoGym normalizes it again.
        let (nx, ny) = normalized(-(y[b] - y[a]), x[b] - x[a]);
        let (fnx, fny) = (
            nx * OBJECT_PENALTY * (BASE_PENETRATION + dist),
            ny * OBJECT_PENALTY * (BASE_PENETRATION + dist),
        );
        let (unx, uny) = normalized(nx, ny);
        let (ux, uy) = (&self.p.ux, &self.p.uy);
        let dp = unx * ux[pt] + uny * uy[pt];
        let da = unx * ux[a] + uny * uy[a];
        let db = unx * ux[b] + uny * uy[b];
        // Negation is exact, so -u equals EvoGym's u * (-1).
        let (d1x, d1y) = (-unx * dp * CONTACT_DAMPING, -uny * dp * CONTACT_DAMPING);
        let (d2x, d2y) = (
            unx * 1.0 * da * CONTACT_DAMPING,
            uny * 1.0 * da * CONTACT_DAMPING,
        );
        let (d3x, d3y) = (
            unx * 1.0 * db * CONTACT_DAMPING,
            uny * 1.0 * db * CONTACT_DAMPING,
        );
        self.cx[pt] += fnx + d1x;
        self.cy[pt] += fny + d1y;
        self.cx[a] -= fnx / 2.0 + d2x / 2.0;
        self.cy[a] -= fny / 2.0 + d2y / 2.0;
        self.cx[b] -= fnx / 2.0 + d3x / 2.0;
        self.cy[b] -= fny / 2.0 + d3y / 2.0;
        // Friction along the tangent R90(n), oriented against the point's true velocity.
        let (mut tx, mut ty) = (-uny, unx);
        let mut s = tx * ux[pt] + ty * uy[pt];
        let normal_mag = (fnx * fnx + fny * fny).sqrt();
        if s < 0.0 {
            s *= -1.0;
            tx *= -1.0;
            ty *= -1.0;
        }
        let th = (s / (DYNAMIC_FRICTION * normal_mag)).tanh();
        let ffx = -(FRICTION * tx) * DYNAMIC_FRICTION * normal_mag * th;
        let ffy = -(FRICTION * ty) * DYNAMIC_FRICTION * normal_mag * th;
        self.cx[pt] += ffx;
        self.cy[pt] += ffy;
        self.cx[a] -= ffx / 2.0;
        self.cy[a] -= ffy / 2.0;
        self.cx[b] -= ffx / 2.0;
        self.cy[b] -= ffy / 2.0;
    }
}

/// `Boxel::point_in_boxel`: inclusive point-in-quad test, the quad (corners TL,
/// TR, BR, BL as x, y pairs) split along its TL–BR diagonal.
#[inline(always)]
fn point_in_quad(px: f64, py: f64, q: [f64; 8]) -> bool {
    let (tlx, tly) = (q[0] - px, q[1] - py);
    let (trx, try_) = (q[2] - px, q[3] - py);
    let (brx, bry) = (q[4] - px, q[5] - py);
    let (blx, bly) = (q[6] - px, q[7] - py);
    let cross = |ax: f64, ay: f64, bx: f64, by: f64| ax * by - ay * bx;
    let a = cross(tlx, tly, trx, try_);
    let b = cross(trx, try_, brx, bry);
    let c = cross(brx, bry, tlx, tly);
    if c * a >= 0.0 && c * b >= 0.0 {
        return true;
    }
    let d = cross(tlx, tly, blx, bly);
    let e = cross(blx, bly, brx, bry);
    c * d >= 0.0 && c * e >= 0.0
}

/// True if any corner of `main` selected by `mask` lies in the quad `reference`.
#[inline(always)]
fn any_corner_inside(main: &[f64; 8], mask: u8, reference: &[f64; 8]) -> bool {
    (0..4).any(|k| mask & (1 << k) != 0 && point_in_quad(main[2 * k], main[2 * k + 1], *reference))
}

/// Eigen's `normalized()`: v / |v| unless |v|² is 0.
#[inline]
fn normalized(x: f64, y: f64) -> (f64, f64) {
    let z = x * x + y * y;
    if z > 0.0 {
        let n = z.sqrt();
        (x / n, y / n)
    } else {
        (x, y)
    }
}
