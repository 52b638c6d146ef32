//! Plum blossom pile fields (section 4.1, Fig. 3): E1, E2, E3, or a field a user brings.
//!
//! A pile is a point: the centre of its flat top, with the surface normal straight up. Positions are
//! drawn uniformly on the square field by dart throwing with a minimum spacing, from a seed
//! (ChaCha8), so the same seed gives bit-identical piles on every machine.
//! - **E1**: random positions, all tops at height 0.
//! - **E2**: random positions, heights uniform in `[0, e2_max_height]` (our choice: 40 mm).
//! - **E3**: random positions on stairs: the height rises by `e3_step_rise` (25 mm) every
//!   `e3_step_depth` (300 mm) along +x (our choice; Fig. 3c shows stairs, the paper gives no numbers).
//!
//! Nearest-pile queries (foothold snapping, section 3.1) go through k-d trees (kiddo) in 3-D and in
//! the x-y plane, rebuilt whenever a terrain is built or deserialised.

use kiddo::{KdTree, SquaredEuclidean};
use nalgebra::{Point2, Point3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::error::{ConfigError, TerrainError};

/// The kind of field.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EnvKind {
    /// Random positions, equal height.
    E1,
    /// Random positions, random heights.
    E2,
    /// Stairs.
    E3,
    /// A field a user brought (a list of piles).
    Custom,
}

impl std::str::FromStr for EnvKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.to_ascii_lowercase().as_str() {
            "e1" => Ok(Self::E1),
            "e2" => Ok(Self::E2),
            "e3" => Ok(Self::E3),
            other => Err(format!("unknown environment {other:?}: use e1, e2 or e3")),
        }
    }
}

impl std::fmt::Display for EnvKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::E1 => "e1",
            Self::E2 => "e2",
            Self::E3 => "e3",
            Self::Custom => "custom",
        })
    }
}

/// Parameters of the field generators.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TerrainParams {
    /// Side of the square field [m] (section 4.1: 1.2 m).
    pub size: f64,
    /// Minimum distance between pile centres in x-y [m] (our choice: 40 mm).
    pub min_spacing: f64,
    /// Radius of a pile's flat top [m], for drawing and documentation (our choice: 15 mm).
    pub pile_radius: f64,
    /// E2: largest pile height [m].
    pub e2_max_height: f64,
    /// E3: depth of one stair [m].
    pub e3_step_depth: f64,
    /// E3: rise of one stair [m].
    pub e3_step_rise: f64,
    /// Dart-throwing attempts per pile before giving up.
    pub attempts_per_pile: usize,
}

impl Default for TerrainParams {
    fn default() -> Self {
        Self {
            size: 1.2,
            min_spacing: 0.04,
            pile_radius: 0.015,
            e2_max_height: 0.04,
            e3_step_depth: 0.3,
            e3_step_rise: 0.025,
            attempts_per_pile: 2000,
        }
    }
}

impl TerrainParams {
    /// Checks every value.
    pub fn validate(&self) -> Result<(), ConfigError> {
        for (name, v) in [
            ("terrain.size", self.size),
            ("terrain.pile_radius", self.pile_radius),
            ("terrain.e3_step_depth", self.e3_step_depth),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(ConfigError::invalid(name, "must be finite and positive"));
            }
        }
        for (name, v) in [
            ("terrain.min_spacing", self.min_spacing),
            ("terrain.e2_max_height", self.e2_max_height),
            ("terrain.e3_step_rise", self.e3_step_rise),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(ConfigError::invalid(name, "must be finite and >= 0"));
            }
        }
        if self.attempts_per_pile == 0 {
            return Err(ConfigError::invalid(
                "terrain.attempts_per_pile",
                "must be at least 1",
            ));
        }
        Ok(())
    }

    /// The most piles that could ever be placed at [`Self::min_spacing`] on the field: disks of
    /// diameter `min_spacing` around the centres do not overlap and lie in a square of side
    /// `size + min_spacing`, and no packing of equal disks covers more than pi/(2 sqrt 3) (about
    /// 0.907, the hexagonal packing) of an area. Dart throwing stalls well below it (about 0.55,
    /// random sequential adsorption), so a request above it is certainly refused, at once,
    /// without a placement attempt. `usize::MAX` for a spacing of 0.
    pub fn max_piles(&self) -> usize {
        if self.min_spacing <= 0.0 {
            return usize::MAX;
        }
        let side = self.size + self.min_spacing;
        let disk = std::f64::consts::PI * self.min_spacing * self.min_spacing / 4.0;
        let bound = std::f64::consts::PI / (2.0 * 3f64.sqrt()) * side * side / disk;
        if bound.is_finite() && bound < usize::MAX as f64 {
            bound.floor() as usize
        } else {
            usize::MAX
        }
    }
}

/// One pile: the centre of its flat top.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Pile {
    /// Top centre in the world frame [m].
    pub top: Point3<f64>,
}

/// The serialised form of a terrain: what a user writes to bring a field of their own.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TerrainData {
    /// Kind of field (`custom` for a field of one's own).
    pub kind: EnvKind,
    /// Side of the square field [m]; the field is `[0, size]^2`.
    pub size: f64,
    /// Radius of the pile tops [m].
    pub pile_radius: f64,
    /// Seed the field was generated from, if any.
    #[serde(default)]
    pub seed: Option<u64>,
    /// The piles.
    pub piles: Vec<Pile>,
}

/// A field of piles with nearest-neighbour indices.
#[derive(Clone)]
pub struct Terrain {
    data: TerrainData,
    tree3: KdTree<f64, 3>,
    tree2: KdTree<f64, 2>,
}

impl std::fmt::Debug for Terrain {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Terrain")
            .field("kind", &self.data.kind)
            .field("size", &self.data.size)
            .field("piles", &self.data.piles.len())
            .finish()
    }
}

impl PartialEq for Terrain {
    fn eq(&self, other: &Self) -> bool {
        self.data == other.data
    }
}

impl Serialize for Terrain {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        self.data.serialize(s)
    }
}

impl<'de> Deserialize<'de> for Terrain {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let data = TerrainData::deserialize(d)?;
        Terrain::from_data(data).map_err(serde::de::Error::custom)
    }
}

impl Terrain {
    /// Generates a field of `kind` with `piles` piles from `seed`.
    pub fn generate(
        kind: EnvKind,
        piles: usize,
        seed: u64,
        params: &TerrainParams,
    ) -> Result<Self, TerrainError> {
        params.validate()?;
        if piles == 0 {
            return Err(TerrainError::Empty);
        }
        if kind == EnvKind::Custom {
            return Err(
                ConfigError::invalid("kind", "custom fields are loaded, not generated").into(),
            );
        }
        if piles > params.max_piles() {
            return Err(TerrainError::CannotFit {
                requested: piles,
                max: params.max_piles(),
                spacing: params.min_spacing,
                size: params.size,
            });
        }
        // The stream of one seed is split by kind so that E1/E2/E3 of one seed share positions
        // only by design choice: they do (same position stream), heights come from a second stream.
        let mut pos_rng = ChaCha8Rng::seed_from_u64(seed);
        let mut height_rng = ChaCha8Rng::seed_from_u64(seed ^ 0x9e37_79b9_7f4a_7c15);
        let size = params.size;
        let spacing2 = params.min_spacing * params.min_spacing;
        let mut placed: Vec<Pile> = Vec::with_capacity(piles);
        let mut index: KdTree<f64, 2> = KdTree::with_capacity(piles);
        let budget = params.attempts_per_pile.saturating_mul(piles);
        let mut tries = 0usize;
        while placed.len() < piles {
            if tries >= budget {
                return Err(TerrainError::TooDense {
                    requested: piles,
                    placed: placed.len(),
                    spacing: params.min_spacing,
                    size,
                });
            }
            tries += 1;
            let x = pos_rng.random_range(0.0..size);
            let y = pos_rng.random_range(0.0..size);
            if !placed.is_empty() && params.min_spacing > 0.0 {
                let nn = index.nearest_one::<SquaredEuclidean>(&[x, y]);
                if nn.distance < spacing2 {
                    continue;
                }
            }
            let z = match kind {
                EnvKind::E1 | EnvKind::Custom => 0.0,
                EnvKind::E2 => height_rng.random_range(0.0..=params.e2_max_height),
                EnvKind::E3 => (x / params.e3_step_depth).floor() * params.e3_step_rise,
            };
            index.add(&[x, y], placed.len() as u64);
            placed.push(Pile {
                top: Point3::new(x, y, z),
            });
        }
        Self::from_data(TerrainData {
            kind,
            size,
            pile_radius: params.pile_radius,
            seed: Some(seed),
            piles: placed,
        })
    }

    /// Builds a terrain from a list of piles, checking it.
    pub fn from_data(data: TerrainData) -> Result<Self, TerrainError> {
        if data.piles.is_empty() {
            return Err(TerrainError::Empty);
        }
        if !(data.size.is_finite() && data.size > 0.0) {
            return Err(ConfigError::invalid("size", "must be finite and positive").into());
        }
        if !(data.pile_radius.is_finite() && data.pile_radius > 0.0) {
            return Err(ConfigError::invalid("pile_radius", "must be finite and positive").into());
        }
        let mut tree3 = KdTree::with_capacity(data.piles.len());
        let mut tree2 = KdTree::with_capacity(data.piles.len());
        for (i, p) in data.piles.iter().enumerate() {
            if !p.top.iter().all(|v| v.is_finite()) {
                return Err(TerrainError::NonFinite { index: i });
            }
            tree3.add(&[p.top.x, p.top.y, p.top.z], i as u64);
            tree2.add(&[p.top.x, p.top.y], i as u64);
        }
        Ok(Self { data, tree3, tree2 })
    }

    /// The serialisable description.
    pub fn data(&self) -> &TerrainData {
        &self.data
    }

    /// Kind of field.
    pub fn kind(&self) -> EnvKind {
        self.data.kind
    }

    /// Side of the square field [m].
    pub fn size(&self) -> f64 {
        self.data.size
    }

    /// The piles.
    pub fn piles(&self) -> &[Pile] {
        &self.data.piles
    }

    /// Surface normal at a pile top (flat tops: straight up).
    pub fn normal(&self, _pile: usize) -> Vector3<f64> {
        Vector3::z()
    }

    /// The pile whose top is nearest to `p` in 3-D: `(index, distance [m])`.
    pub fn nearest(&self, p: &Point3<f64>) -> (usize, f64) {
        let nn = self.tree3.nearest_one::<SquaredEuclidean>(&[p.x, p.y, p.z]);
        (nn.item as usize, nn.distance.sqrt())
    }

    /// The `k` piles nearest to `p` in 3-D, nearest first.
    pub fn nearest_n(&self, p: &Point3<f64>, k: usize) -> Vec<(usize, f64)> {
        self.tree3
            .nearest_n::<SquaredEuclidean>(&[p.x, p.y, p.z], k)
            .into_iter()
            .map(|nn| (nn.item as usize, nn.distance.sqrt()))
            .collect()
    }

    /// The pile nearest to `p` in the x-y plane: `(index, distance [m])`.
    pub fn nearest_planar(&self, p: &Point2<f64>) -> (usize, f64) {
        let nn = self.tree2.nearest_one::<SquaredEuclidean>(&[p.x, p.y]);
        (nn.item as usize, nn.distance.sqrt())
    }

    /// The top of pile `i`.
    pub fn top(&self, i: usize) -> Point3<f64> {
        self.data.piles[i].top
    }
}

/// A seeded family of generated fields: what `--fields N --field-seed S` trains or evaluates on.
///
/// Field `i` (0-based) has kind `kinds[i % kinds.len()]` and `piles` piles, generated from seed
/// `first_seed + i` ([`Terrain::generate`]). A field's pile *layout* (x-y) depends on its seed only,
/// not on its kind, so two families hold no common layout exactly when their seed ranges are
/// disjoint (docs/results/protocol.md gives the ranges for training, tuning and reporting).
/// `--env mixed` is `kinds = [e1, e2, e3]`: every third field of each kind, each a new layout.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FieldFamily {
    /// Kinds, in turn (one kind, or `[e1, e2, e3]` for `mixed`).
    pub kinds: Vec<EnvKind>,
    /// Piles of every field.
    pub piles: usize,
    /// Seed of field 0.
    pub first_seed: u64,
    /// Fields in the family.
    pub count: usize,
}

/// The most fields a [`FieldFamily`] holds (each is generated and kept in memory).
pub const MAX_FAMILY_FIELDS: usize = 100_000;

impl FieldFamily {
    /// `count` fields of one kind from `first_seed`.
    pub fn of_kind(kind: EnvKind, piles: usize, first_seed: u64, count: usize) -> Self {
        Self {
            kinds: vec![kind],
            piles,
            first_seed,
            count,
        }
    }

    /// `count` fields of E1, E2 and E3 in turn from `first_seed` (`--env mixed`).
    pub fn mixed(piles: usize, first_seed: u64, count: usize) -> Self {
        Self {
            kinds: vec![EnvKind::E1, EnvKind::E2, EnvKind::E3],
            piles,
            first_seed,
            count,
        }
    }

    /// Checks the family: at least one field and one kind, no `custom` kind, piles, seeds that do
    /// not overflow.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.count == 0 || self.count > MAX_FAMILY_FIELDS {
            return Err(ConfigError::invalid(
                "fields",
                format!("{} fields: must be 1 to {MAX_FAMILY_FIELDS}", self.count),
            ));
        }
        if self.kinds.is_empty() || self.kinds.contains(&EnvKind::Custom) {
            return Err(ConfigError::invalid(
                "fields.kinds",
                "must name e1, e2 or e3 at least once (custom fields are loaded, not generated)",
            ));
        }
        if self.piles == 0 {
            return Err(ConfigError::invalid("fields.piles", "must be at least 1"));
        }
        if self.first_seed.checked_add(self.count as u64).is_none() {
            return Err(ConfigError::invalid(
                "field_seed",
                format!(
                    "{} + {} fields overflows the seeds",
                    self.first_seed, self.count
                ),
            ));
        }
        Ok(())
    }

    /// Kind and seed of field `i`.
    pub fn member(&self, i: usize) -> (EnvKind, u64) {
        (self.kinds[i % self.kinds.len()], self.first_seed + i as u64)
    }

    /// The seeds of the family, field 0 first.
    pub fn seeds(&self) -> std::ops::Range<u64> {
        self.first_seed..self.first_seed + self.count as u64
    }

    /// Whether `seed` (of any kind) is one of the family's: a field of that seed shares a layout
    /// with one of the family's.
    pub fn holds_layout(&self, seed: u64) -> bool {
        self.seeds().contains(&seed)
    }

    /// Whether the kind is `mixed` (`e1, e2, e3` in turn).
    pub fn is_mixed(&self) -> bool {
        self.kinds == [EnvKind::E1, EnvKind::E2, EnvKind::E3]
    }

    /// `e3/150 seeds 1-64` (or `mixed/150 ...`), for logs and reports.
    pub fn label(&self) -> String {
        let kind = if self.is_mixed() {
            "mixed".to_string()
        } else {
            self.kinds
                .iter()
                .map(|k| k.to_string())
                .collect::<Vec<_>>()
                .join("+")
        };
        let last = self.first_seed + self.count as u64 - 1;
        if self.count == 1 {
            format!("{kind}/{} seed {}", self.piles, self.first_seed)
        } else {
            format!("{kind}/{} seeds {}-{last}", self.piles, self.first_seed)
        }
    }

    /// Generates field `i`.
    pub fn generate(&self, i: usize, params: &TerrainParams) -> Result<Terrain, TerrainError> {
        let (kind, seed) = self.member(i);
        Terrain::generate(kind, self.piles, seed, params)
    }

    /// Generates every field, field 0 first.
    pub fn generate_all(&self, params: &TerrainParams) -> Result<Vec<Terrain>, TerrainError> {
        self.validate()?;
        (0..self.count).map(|i| self.generate(i, params)).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_same_seed_gives_bit_identical_terrain() {
        let p = TerrainParams::default();
        for kind in [EnvKind::E1, EnvKind::E2, EnvKind::E3] {
            let a = Terrain::generate(kind, 150, 42, &p).unwrap();
            let b = Terrain::generate(kind, 150, 42, &p).unwrap();
            let bits = |t: &Terrain| {
                t.piles()
                    .iter()
                    .flat_map(|p| p.top.iter().map(|v| v.to_bits()).collect::<Vec<_>>())
                    .collect::<Vec<_>>()
            };
            assert_eq!(bits(&a), bits(&b));
            let c = Terrain::generate(kind, 150, 43, &p).unwrap();
            assert_ne!(bits(&a), bits(&c));
        }
    }

    #[test]
    fn piles_keep_the_minimum_spacing_and_stay_on_the_field() {
        let p = TerrainParams::default();
        for (kind, n) in [(EnvKind::E1, 300), (EnvKind::E2, 200), (EnvKind::E3, 150)] {
            let t = Terrain::generate(kind, n, 3, &p).unwrap();
            assert_eq!(t.piles().len(), n);
            for (i, a) in t.piles().iter().enumerate() {
                assert!(a.top.x >= 0.0 && a.top.x < p.size && a.top.y >= 0.0 && a.top.y < p.size);
                for b in &t.piles()[i + 1..] {
                    let d = ((a.top.x - b.top.x).powi(2) + (a.top.y - b.top.y).powi(2)).sqrt();
                    assert!(d >= p.min_spacing, "{d}");
                }
            }
        }
    }

    #[test]
    fn more_piles_than_can_fit_are_refused_before_any_placement_and_fewer_are_not() {
        let p = TerrainParams::default();
        let max = p.max_piles();
        // 1.2 m field, 40 mm spacing: a hexagonal packing of the 1.24 m square holds 1 109.
        assert_eq!(max, 1109);
        let e = Terrain::generate(EnvKind::E3, 5000, 1, &p).unwrap_err();
        assert!(
            matches!(
                e,
                TerrainError::CannotFit {
                    requested: 5000,
                    max: 1109,
                    ..
                }
            ),
            "{e}"
        );
        assert!(e.to_string().contains("at most 1109"), "{e}");
        // Just above the bound: still refused without an attempt.
        let e = Terrain::generate(EnvKind::E1, max + 1, 1, &p).unwrap_err();
        assert!(matches!(e, TerrainError::CannotFit { .. }), "{e}");
        // Below it, dart throwing is tried and gives up as before (it stalls near 0.55).
        let few = TerrainParams {
            attempts_per_pile: 5,
            ..p.clone()
        };
        let e = Terrain::generate(EnvKind::E1, max, 1, &few).unwrap_err();
        assert!(matches!(e, TerrainError::TooDense { .. }), "{e}");
        let none = TerrainParams {
            min_spacing: 0.0,
            ..p
        };
        assert_eq!(none.max_piles(), usize::MAX);
    }

    #[test]
    fn heights_follow_the_kind() {
        let p = TerrainParams::default();
        let e1 = Terrain::generate(EnvKind::E1, 100, 1, &p).unwrap();
        assert!(e1.piles().iter().all(|q| q.top.z == 0.0));
        let e2 = Terrain::generate(EnvKind::E2, 100, 1, &p).unwrap();
        assert!(e2
            .piles()
            .iter()
            .all(|q| (0.0..=p.e2_max_height).contains(&q.top.z)));
        assert!(e2.piles().iter().any(|q| q.top.z > 0.0));
        let e3 = Terrain::generate(EnvKind::E3, 100, 1, &p).unwrap();
        for q in e3.piles() {
            let step = (q.top.x / p.e3_step_depth).floor();
            assert_eq!(q.top.z, step * p.e3_step_rise);
        }
    }

    #[test]
    fn too_many_piles_is_an_error_not_a_hang() {
        let p = TerrainParams {
            attempts_per_pile: 50,
            ..TerrainParams::default()
        };
        // More than could ever fit: refused before any attempt.
        let err = Terrain::generate(EnvKind::E1, 5000, 1, &p).unwrap_err();
        assert!(matches!(err, TerrainError::CannotFit { .. }), "{err}");
        // Under the packing bound but past what dart throwing reaches: its attempts run out.
        let err = Terrain::generate(EnvKind::E1, 1000, 1, &p).unwrap_err();
        assert!(matches!(err, TerrainError::TooDense { .. }), "{err}");
    }

    #[test]
    fn nearest_lookup_matches_brute_force() {
        let t = Terrain::generate(EnvKind::E2, 200, 9, &TerrainParams::default()).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for _ in 0..500 {
            let q = Point3::new(
                rng.random_range(-0.1..1.3),
                rng.random_range(-0.1..1.3),
                rng.random_range(-0.1..0.2),
            );
            let (i, d) = t.nearest(&q);
            let best = t
                .piles()
                .iter()
                .map(|p| (p.top - q).norm())
                .fold(f64::INFINITY, f64::min);
            assert!((d - best).abs() < 1e-12);
            assert!(((t.top(i) - q).norm() - best).abs() < 1e-12);
        }
    }

    #[test]
    fn a_terrain_round_trips_through_json_and_bad_piles_are_rejected() {
        let t = Terrain::generate(EnvKind::E3, 50, 2, &TerrainParams::default()).unwrap();
        let json = serde_json::to_string(&t).unwrap();
        let back: Terrain = serde_json::from_str(&json).unwrap();
        assert_eq!(t, back);
        let empty = r#"{"kind":"custom","size":1.0,"pile_radius":0.01,"piles":[]}"#;
        assert!(serde_json::from_str::<Terrain>(empty).is_err());
        let unknown = r#"{"kind":"custom","size":1.0,"pile_radius":0.01,"piles":[{"top":[0.1,0.1,0.0]}],"extra":1}"#;
        assert!(serde_json::from_str::<Terrain>(unknown).is_err());
        let ok =
            r#"{"kind":"custom","size":1.0,"pile_radius":0.01,"piles":[{"top":[0.1,0.1,0.0]}]}"#;
        assert_eq!(
            serde_json::from_str::<Terrain>(ok).unwrap().piles().len(),
            1
        );
    }

    #[test]
    fn a_family_gives_each_field_its_own_seed_and_kinds_in_turn() {
        let p = TerrainParams::default();
        let sut = FieldFamily::mixed(60, 10, 5);
        sut.validate().unwrap();
        let fields = sut.generate_all(&p).unwrap();
        let kinds: Vec<EnvKind> = fields.iter().map(|t| t.kind()).collect();
        assert_eq!(
            kinds,
            [
                EnvKind::E1,
                EnvKind::E2,
                EnvKind::E3,
                EnvKind::E1,
                EnvKind::E2
            ]
        );
        let seeds: Vec<Option<u64>> = fields.iter().map(|t| t.data().seed).collect();
        assert_eq!(seeds, [Some(10), Some(11), Some(12), Some(13), Some(14)]);
        assert_eq!(
            fields[3],
            Terrain::generate(EnvKind::E1, 60, 13, &p).unwrap()
        );
        // Every field a new layout: no two share their first pile's x-y.
        for (i, a) in fields.iter().enumerate() {
            for b in &fields[i + 1..] {
                assert_ne!(a.piles()[0].top.xy(), b.piles()[0].top.xy());
            }
        }
        assert!(sut.holds_layout(14) && !sut.holds_layout(15) && !sut.holds_layout(9));
        assert_eq!(sut.label(), "mixed/60 seeds 10-14");
    }

    #[test]
    fn a_family_without_fields_or_with_a_custom_kind_is_refused() {
        let mut f = FieldFamily::of_kind(EnvKind::E3, 150, 1, 0);
        assert!(f.validate().is_err());
        f.count = 2;
        f.validate().unwrap();
        f.kinds = vec![EnvKind::Custom];
        assert!(f.validate().is_err());
        let overflow = FieldFamily::of_kind(EnvKind::E1, 10, u64::MAX, 2);
        assert!(overflow.validate().is_err());
    }
}
