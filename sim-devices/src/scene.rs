//! The simulated hidden scene of the tag experiments (docs/design.md 4.2): one or more tags mounted on
//! the 2-axis stage, seen as an intensity image of the relay wall by the SPAD camera in
//! photon-counting mode.
//!
//! The wall image is the analytic model of `recon::localize` (docs/physics-references.md D.1),
//! used, not copied: [`allphotons_recon::localize::synth::render`] gives, per pixel, the tags'
//! direct light averaged over the pixel footprint and the optional second bounces off a Lambertian
//! floor ([`FloorClutter`]) and further reflectors such as side walls ([`ReflectorClutter`]). Units: a tag emits isotropically `intensity` photons/s/sr per mW of
//! laser excitation reaching the scene (laser power times the AOTF transmission at the selected
//! wavelength: the tag's emission follows its excitation, and with emission off the tags are dark);
//! a pixel counts the fraction `efficiency` of the photons that reach its footprint on the wall
//! (the wall gain of the model is `efficiency x footprint area`, so the image of one tag sums to
//! `efficiency x intensity x` the solid angle the wall subtends from the tag). Every pixel also
//! sees an ambient background (`background_cps`) and dark counts, independent of the laser.
//!
//! Counting: a frame of exposure `T` holds per pixel a Poisson count with mean `T r / (1 + r
//! tau)`, `r` the pixel's total rate and `tau` the dead time (non-paralysable detector, as in
//! [`crate::spad`]); counts saturate at 65535.
//!
//! Tags follow the stage: tag `k` is at `origin + offset_k + sum_i x_i axis_i` in the wall
//! frame, with `x_i` the position of stage axis `i` in mm read through [`StageHandle`] when the
//! frame is drawn (so a frame drawn during a move sees the carriage where it is then).
//!
//! Because the image model is the reconstruction's own, the tests built on this scene check the
//! camera, the stage and the estimator's use of them (noise, rates, displacements), not the
//! physics of the model.

use allphotons_recon::localize::synth::{render, FloorClutter, ReflectorClutter, Scene, Tag};
use allphotons_recon::localize::{Background, LocalizeError, Vec3, Wall};
use rand::SeedableRng;
use thiserror::Error;

use crate::spad::{Frame, Mode};
use crate::stage::StageHandle;

/// Problems with a scene.
#[derive(Debug, Clone, PartialEq, Error)]
#[non_exhaustive]
pub enum SceneError {
    /// A number is out of range.
    #[error("{name}: {expected}, got {value}")]
    BadParameter {
        /// Which parameter.
        name: &'static str,
        /// The value.
        value: f64,
        /// What is allowed.
        expected: &'static str,
    },
    /// The stage has fewer axes than the mount uses.
    #[error("the tag mount uses {needed} stage axes but the stage has {got}")]
    Axes {
        /// Axes of the mount.
        needed: usize,
        /// Axes of the stage.
        got: usize,
    },
    /// The wall or the image model refused the geometry.
    #[error("tag scene geometry: {0}")]
    Geometry(#[from] LocalizeError),
}

/// A planar relay wall seen by the camera: pixel `(r, c)` looks at `origin + c u_step + r
/// v_step` (metres, wall frame).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WallGrid {
    /// Wall point of pixel (0, 0), metres.
    pub origin_m: Vec3,
    /// Step between columns on the wall, metres.
    pub u_step_m: Vec3,
    /// Step between rows on the wall, metres.
    pub v_step_m: Vec3,
    /// Wall normal, pointing to the hidden side.
    pub normal: Vec3,
}

/// A tag on the stage's carriage.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HiddenTag {
    /// Position with every stage axis at 0 mm, relative to the mount origin, metres.
    pub offset_m: Vec3,
    /// Radiant intensity, photons/s/sr per mW of excitation.
    pub intensity: f64,
}

/// How the stage carries the tags in the wall frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Mount {
    /// Where the carriage reference is with every axis at 0 mm, metres (wall frame).
    pub origin_m: Vec3,
    /// Per stage axis: the carriage displacement per mm of that axis, metres (wall frame; a
    /// unit direction times 1e-3 for a calibrated stage).
    pub axis_m_per_mm: Vec<Vec3>,
}

/// Everything about the hidden scene and the camera's view of it.
#[derive(Debug, Clone, PartialEq)]
pub struct TagSceneConfig {
    /// Camera rows.
    pub rows: usize,
    /// Camera columns.
    pub cols: usize,
    /// The wall the camera sees.
    pub wall: WallGrid,
    /// Fraction of the photons reaching a pixel's footprint that the pixel counts (wall albedo,
    /// collection, detection), in (0, 1].
    pub efficiency: f64,
    /// The tags.
    pub tags: Vec<HiddenTag>,
    /// The stage mount.
    pub mount: Mount,
    /// Optional second bounce off a floor (its albedo scales the relayed light).
    pub floor: Option<FloorClutter>,
    /// Second bounces off further reflectors (side walls, a ceiling), each with its albedo.
    pub reflectors: Vec<ReflectorClutter>,
    /// Ambient background per pixel, counts/s.
    pub background_cps: f64,
    /// Dark count rate per pixel, Hz.
    pub dark_count_rate_hz: f64,
    /// Dead time after a detection, ns.
    pub dead_time_ns: f64,
    /// Footprint quadrature points per pixel axis (1..=4).
    pub subpixel: usize,
}

impl TagSceneConfig {
    /// A 32 x 32 camera on a 0.6 m square wall patch at z = 0 (normal +z), one tag of 2e6
    /// photons/s/sr per mW 0.3 m in front of the wall, carried by a stage whose axis 0 moves
    /// along x and axis 1 along z (depth), with the carriage 25 mm from the wall centre at
    /// axis positions (25, 25) mm, efficiency 0.05, background 20 counts/s, dark 100 Hz,
    /// dead time 50 ns, no floor or other reflector.
    pub fn example() -> Self {
        let pitch = 0.6 / 32.0;
        let o = -0.3 + 0.5 * pitch;
        Self {
            rows: 32,
            cols: 32,
            wall: WallGrid {
                origin_m: [o, o, 0.0],
                u_step_m: [pitch, 0.0, 0.0],
                v_step_m: [0.0, pitch, 0.0],
                normal: [0.0, 0.0, 1.0],
            },
            efficiency: 0.05,
            tags: vec![HiddenTag {
                offset_m: [0.0, 0.0, 0.0],
                intensity: 2e6,
            }],
            mount: Mount {
                origin_m: [-0.025, 0.02, 0.275],
                axis_m_per_mm: vec![[1e-3, 0.0, 0.0], [0.0, 0.0, 1e-3]],
            },
            floor: None,
            reflectors: Vec::new(),
            background_cps: 20.0,
            dark_count_rate_hz: 100.0,
            dead_time_ns: 50.0,
            subpixel: 4,
        }
    }
}

/// The scene with its wall model built once.
#[derive(Debug, Clone)]
pub struct TagScene {
    config: TagSceneConfig,
    wall: Wall,
}

impl TagScene {
    /// Checks the configuration and builds the wall (gain `efficiency x footprint area`).
    pub fn new(config: TagSceneConfig) -> Result<Self, SceneError> {
        let bad = |name, value: f64, expected| {
            Err(SceneError::BadParameter {
                name,
                value,
                expected,
            })
        };
        if !(config.efficiency > 0.0 && config.efficiency <= 1.0) {
            return bad("efficiency", config.efficiency, "must be in (0, 1]");
        }
        for (name, v) in [
            ("background_cps", config.background_cps),
            ("dark_count_rate_hz", config.dark_count_rate_hz),
            ("dead_time_ns", config.dead_time_ns),
        ] {
            if !(v >= 0.0 && v.is_finite()) {
                return bad(name, v, "must be >= 0 and finite");
            }
        }
        if let Some(t) = config
            .tags
            .iter()
            .find(|t| !(t.intensity >= 0.0 && t.intensity.is_finite()))
        {
            return bad("tag intensity", t.intensity, "must be >= 0 and finite");
        }
        let w = config.wall;
        let planar = Wall::planar(
            config.rows,
            config.cols,
            w.origin_m,
            w.u_step_m,
            w.v_step_m,
            w.normal,
        )?;
        let u = w.u_step_m;
        let v = w.v_step_m;
        let cross = [
            u[1] * v[2] - u[2] * v[1],
            u[2] * v[0] - u[0] * v[2],
            u[0] * v[1] - u[1] * v[0],
        ];
        let area = (cross[0] * cross[0] + cross[1] * cross[1] + cross[2] * cross[2]).sqrt();
        let wall = planar.with_gain(vec![config.efficiency * area; config.rows * config.cols])?;
        // Render once at the origin to let the model check the rest (subpixel, floor).
        let scene = Self { config, wall };
        let zeros = vec![0.0; scene.config.mount.axis_m_per_mm.len()];
        scene.rate(&zeros, 1.0)?;
        Ok(scene)
    }

    /// The configuration.
    pub fn config(&self) -> &TagSceneConfig {
        &self.config
    }

    /// The wall as the image model sees it (with the gain), for fitting the camera's images.
    pub fn wall(&self) -> &Wall {
        &self.wall
    }

    /// The tags in the wall frame with the stage at `stage_mm`, intensities scaled to counts/s
    /// in image units at `excitation_mw` (what the fits estimate, per second of exposure).
    pub fn tags_at(&self, stage_mm: &[f64], excitation_mw: f64) -> Vec<Tag> {
        let m = &self.config.mount;
        let mut carriage = m.origin_m;
        for (axis, x) in m.axis_m_per_mm.iter().zip(stage_mm) {
            for a in 0..3 {
                carriage[a] += axis[a] * x;
            }
        }
        self.config
            .tags
            .iter()
            .map(|t| Tag {
                position: [
                    carriage[0] + t.offset_m[0],
                    carriage[1] + t.offset_m[1],
                    carriage[2] + t.offset_m[2],
                ],
                intensity: t.intensity * excitation_mw,
            })
            .collect()
    }

    /// Background plus dark counts per pixel, counts/s.
    pub fn background_rate(&self) -> f64 {
        self.config.background_cps + self.config.dark_count_rate_hz
    }

    /// Detection rate per pixel before dead time, counts/s, row-major.
    pub fn rate(&self, stage_mm: &[f64], excitation_mw: f64) -> Result<Vec<f64>, SceneError> {
        let scene = Scene {
            tags: self.tags_at(stage_mm, excitation_mw.max(0.0)),
            background: Background::Constant,
            background_coefficients: vec![self.background_rate()],
            clutter: self.config.floor,
            reflectors: self.config.reflectors.clone(),
            subpixel: self.config.subpixel,
        };
        Ok(render(&self.wall, &scene)?)
    }

    /// Expected counts per pixel in an exposure of `exposure_s`, dead time included.
    pub fn expected_counts(
        &self,
        stage_mm: &[f64],
        excitation_mw: f64,
        exposure_s: f64,
    ) -> Result<Vec<f64>, SceneError> {
        let tau = self.config.dead_time_ns * 1e-9;
        Ok(self
            .rate(stage_mm, excitation_mw)?
            .into_iter()
            .map(|r| exposure_s * r / (1.0 + r * tau))
            .collect())
    }
}

/// The scene as the camera reads it out: frames of counts following the stage.
#[derive(Debug, Clone)]
pub struct HiddenScene {
    scene: TagScene,
    stage: StageHandle,
    counter: u64,
    rng: rand_pcg::Pcg64Mcg,
    /// Expected counts for the last (stage positions, excitation, exposure).
    cache: Option<(Vec<u64>, Vec<f64>)>,
}

impl HiddenScene {
    /// The scene watched through `stage` (which must have the axes the mount uses).
    pub fn new(scene: TagScene, stage: StageHandle, seed: u64) -> Result<Self, SceneError> {
        let needed = scene.config.mount.axis_m_per_mm.len();
        let got = stage.positions().len();
        if got < needed {
            return Err(SceneError::Axes { needed, got });
        }
        Ok(Self {
            scene,
            stage,
            counter: 0,
            rng: rand_pcg::Pcg64Mcg::seed_from_u64(seed),
            cache: None,
        })
    }

    /// The scene.
    pub fn scene(&self) -> &TagScene {
        &self.scene
    }

    /// Rows and columns of the image.
    pub fn shape(&self) -> (usize, usize) {
        (self.scene.config.rows, self.scene.config.cols)
    }

    /// The frame counter of the next frame.
    pub fn counter(&self) -> u64 {
        self.counter
    }

    /// Skips `n` frame counter values (frames lost on the link).
    pub fn drop_frames(&mut self, n: u64) {
        self.counter += n;
    }

    /// Reads out the next intensity frame: counts per pixel in `exposure_s`, with the stage
    /// where it is now and the tags excited by `excitation_mw`.
    pub fn frame(&mut self, excitation_mw: f64, exposure_s: f64) -> Result<Frame, SceneError> {
        let stage = self.stage.positions();
        let mut key: Vec<u64> = stage.iter().map(|x| x.to_bits()).collect();
        key.extend([excitation_mw.to_bits(), exposure_s.to_bits()]);
        if self.cache.as_ref().map(|c| &c.0) != Some(&key) {
            let mean = self
                .scene
                .expected_counts(&stage, excitation_mw, exposure_s)?;
            self.cache = Some((key, mean));
        }
        let mean = &self.cache.as_ref().expect("just filled").1;
        let data = mean
            .iter()
            .map(|&m| {
                let k = allphotons_recon::stats::poisson(m, &mut self.rng);
                k.min(u16::MAX as f64) as u16
            })
            .collect();
        let (rows, cols) = self.shape();
        let frame = Frame {
            counter: self.counter,
            mode: Mode::PhotonCounting,
            rows,
            cols,
            data,
        };
        self.counter += 1;
        Ok(frame)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stage::SimStage;

    #[test]
    fn bad_configuration_is_named() {
        let mut c = TagSceneConfig::example();
        c.efficiency = 1.5;
        assert_eq!(
            TagScene::new(c).unwrap_err().to_string(),
            "efficiency: must be in (0, 1], got 1.5"
        );
        let mut c = TagSceneConfig::example();
        c.wall.normal = [0.0; 3];
        assert!(matches!(
            TagScene::new(c).unwrap_err(),
            SceneError::Geometry(_)
        ));
        let mut c = TagSceneConfig::example();
        c.mount.axis_m_per_mm.push([0.0, 1e-3, 0.0]);
        let s = TagScene::new(c).unwrap();
        let e = HiddenScene::new(s, SimStage::two_axis().handle(), 1).unwrap_err();
        assert_eq!(e, SceneError::Axes { needed: 3, got: 2 });
    }

    /// A floor and a side wall each add their second bounce (the renderer's, per reflector), and
    /// a bad reflector is refused when the scene is built.
    #[test]
    fn reflectors_add_their_second_bounces() {
        use allphotons_recon::localize::synth::reflector_bounce;
        use allphotons_recon::localize::Reflector;
        let bare = TagScene::new(TagSceneConfig::example()).unwrap();
        let floor = FloorClutter {
            centre: [0.0, -0.35, 0.5],
            normal: [0.0, 1.0, 0.0],
            half_size: 0.5,
            albedo: 0.4,
            patches: 8,
        };
        let side = ReflectorClutter {
            reflector: Reflector {
                name: "left wall".into(),
                centre: [-0.35, 0.0, 0.5],
                normal: [1.0, 0.0, 0.0],
                half_size: [0.5, 0.3],
                patches: [8, 6],
            },
            albedo: 0.6,
        };
        let mut c = TagSceneConfig::example();
        c.floor = Some(floor);
        c.reflectors = vec![side.clone()];
        let room = TagScene::new(c).unwrap();
        let stage = [25.0, 25.0];
        let (a, b) = (
            bare.rate(&stage, 1.0).unwrap(),
            room.rate(&stage, 1.0).unwrap(),
        );
        let tags = bare.tags_at(&stage, 1.0);
        let f = reflector_bounce(bare.wall(), &tags, &floor.into()).unwrap();
        let g = reflector_bounce(bare.wall(), &tags, &side).unwrap();
        assert!(g.iter().sum::<f64>() > 0.0 && f.iter().sum::<f64>() > 0.0);
        for p in 0..a.len() {
            assert!(
                (b[p] - a[p] - f[p] - g[p]).abs() <= 1e-12 * b[p],
                "pixel {p}"
            );
        }
        let mut c = TagSceneConfig::example();
        let mut bad = side;
        bad.reflector.half_size = [0.5, -1.0];
        c.reflectors = vec![bad];
        assert!(TagScene::new(c).is_err());
    }

    #[test]
    fn tags_follow_the_mount() {
        let s = TagScene::new(TagSceneConfig::example()).unwrap();
        let t = s.tags_at(&[25.0, 25.0], 2.0);
        let p = t[0].position;
        assert!((p[0]).abs() < 1e-15 && (p[1] - 0.02).abs() < 1e-15);
        assert!((p[2] - 0.3).abs() < 1e-15);
        assert_eq!(t[0].intensity, 4e6);
        let q = s.tags_at(&[30.0, 15.0], 1.0)[0].position;
        assert!((q[0] - 0.005).abs() < 1e-15 && (q[2] - 0.29).abs() < 1e-15);
    }
}
