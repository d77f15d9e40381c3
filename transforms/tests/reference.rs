//! Transforms against vectors written by their reference implementations
//! (fixtures/generate.py: diffusers, torch, scipy; fixtures/generate_umi.py: UMI's pose code).

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)] // tests may fail loudly

use serde_json::Value;
use touchline_store::nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};
use touchline_store::{ArmState, TrackingState};
use touchline_transforms::{
    ChunkSpec, DdpmSchedule, DrawKey, DrawStream, Rot6dConvention, RotationOut, absolute_pose, geometric,
    relative_chunk, relative_pose, rot6d_from_rotation, rotation_from_rot6d,
};

fn fixture(name: &str) -> Value {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name);
    serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap()
}

fn floats(v: &Value) -> Vec<f64> {
    v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect()
}

#[test]
fn squaredcos_cap_v2_schedule_and_add_noise_match_diffusers() {
    let reference = fixture("ddpm.json");
    let schedule = DdpmSchedule::squaredcos_cap_v2(100).unwrap();
    // diffusers computes in float32; agreement to 1e-6 is what float32 allows.
    for (ours, theirs) in schedule.betas.iter().zip(floats(&reference["betas"])) {
        assert!((ours - theirs).abs() < 1e-6, "beta {ours} vs {theirs}");
    }
    for (k, (ours, theirs)) in schedule
        .alphas_cumprod
        .iter()
        .zip(floats(&reference["alphas_cumprod"]))
        .enumerate()
    {
        assert!((ours - theirs).abs() < 1e-6, "alphas_cumprod[{k}] {ours} vs {theirs}");
    }
    let rows = |v: &Value| -> Vec<Vec<f32>> {
        v.as_array()
            .unwrap()
            .iter()
            .map(|r| floats(r).into_iter().map(|x| x as f32).collect())
            .collect()
    };
    let clean = rows(&reference["clean"]);
    let noise = rows(&reference["noise"]);
    for case in reference["add_noise"].as_array().unwrap() {
        let k = case["k"].as_u64().unwrap() as usize;
        for (row, expected) in rows(&case["noisy"]).iter().enumerate() {
            let ours = schedule.add_noise(&clean[row], &noise[row], k).unwrap();
            for (a, b) in ours.iter().zip(expected) {
                assert!((a - b).abs() < 1e-6, "k={k}: {a} vs {b}");
            }
        }
    }
}

#[test]
fn geometric_draws_have_torch_distribution() {
    let reference = fixture("geometric.json");
    let p = reference["p"].as_f64().unwrap();
    // Our inversion sampler's pmf, exactly: P(K = k) = (1 - p)^k p as torch's log_prob says.
    for (k, pmf) in floats(&reference["pmf"]).iter().enumerate() {
        let ours = (1.0 - p).powi(k as i32) * p;
        assert!((ours - pmf).abs() < 1e-12, "pmf({k})");
    }
    // And the draws: 200000 samples through the counter-based generator, unclipped.
    let n = 200_000u64;
    let draws: Vec<f64> = (0..n)
        .map(|sample| {
            let u = DrawKey {
                seed: 0,
                epoch: 0,
                sample,
            }
            .uniform(DrawStream::NoiseStep, 0);
            geometric(u, p, usize::MAX).unwrap() as f64
        })
        .collect();
    let mean = draws.iter().sum::<f64>() / n as f64;
    let variance = draws.iter().map(|d| (d - mean).powi(2)).sum::<f64>() / n as f64;
    let (torch_mean, torch_variance) = (
        reference["mean"].as_f64().unwrap(),
        reference["variance"].as_f64().unwrap(),
    );
    // Standard error of the mean: sqrt(var / n) ~ 0.044; of torch's own sample mean the same.
    assert!((mean - torch_mean).abs() < 0.2, "mean {mean} vs {torch_mean}");
    assert!((mean - reference["sample_mean"].as_f64().unwrap()).abs() < 0.3);
    assert!(
        (variance / torch_variance - 1.0).abs() < 0.03,
        "variance {variance} vs {torch_variance}"
    );
    let zeros = draws.iter().filter(|d| **d == 0.0).count() as f64 / n as f64;
    assert!((zeros - p).abs() < 0.003, "P(K = 0) = {zeros}");
}

fn pose(p: &Value, q: &Value) -> Isometry3<f64> {
    let p = floats(p);
    let q = floats(q);
    Isometry3::from_parts(
        Translation3::new(p[0], p[1], p[2]),
        UnitQuaternion::from_quaternion(Quaternion::new(q[3], q[0], q[1], q[2])),
    )
}

#[test]
fn relative_poses_and_both_rot6d_conventions_match_scipy() {
    for case in fixture("poses.json").as_array().unwrap() {
        let rel = relative_pose(&pose(&case["p0"], &case["q0_xyzw"]), &pose(&case["p"], &case["q_xyzw"]));
        for (a, b) in rel.translation.vector.iter().zip(floats(&case["p_rel"])) {
            assert!((a - b).abs() < 1e-9);
        }
        let r = rel.rotation.to_rotation_matrix();
        for (convention, key) in [
            (Rot6dConvention::Rows, "rot6d_rows"),
            (Rot6dConvention::Columns, "rot6d_columns"),
        ] {
            for (a, b) in rot6d_from_rotation(&r, convention).iter().zip(floats(&case[key])) {
                assert!((a - b).abs() < 1e-9, "{key}: {a} vs {b}");
            }
        }
    }
}

/// UMI's 6-D pose: position and rotation vector.
fn umi_pose(v: &[f64]) -> Isometry3<f64> {
    Isometry3::new(Vector3::new(v[0], v[1], v[2]), Vector3::new(v[3], v[4], v[5]))
}

#[test]
fn relative_actions_match_umis_own_pose_code() {
    let cases = fixture("umi_poses.json");
    assert!(cases.as_array().unwrap().len() >= 10);
    for case in cases.as_array().unwrap() {
        let base = umi_pose(&floats(&case["base_pose"]));
        let frames: Vec<Vec<ArmState>> = case["chunk_poses"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| vec![ArmState::new(umi_pose(&floats(p)), 0.05, TrackingState::Ok).unwrap()])
            .collect();
        // The chunk relative to the observation pose, as UMI's training transform computes it.
        let mut with_base = vec![vec![ArmState::new(base, 0.05, TrackingState::Ok).unwrap()]];
        with_base.extend(frames.iter().cloned());
        for (convention, key) in [
            (Rot6dConvention::Rows, "relative_pose10d_rows"),
            (Rot6dConvention::Columns, "relative_rot6d_columns"),
        ] {
            let spec = ChunkSpec {
                horizon: 5,
                rotation: RotationOut::Rot6d(convention),
                ..ChunkSpec::default()
            };
            let chunk = relative_chunk(&with_base, 0, &spec).unwrap();
            for (i, expected) in case[key].as_array().unwrap().iter().enumerate() {
                let expected = floats(expected);
                let step = chunk.step(i + 1);
                let (ours, theirs) = match convention {
                    Rot6dConvention::Rows => (&step[..9], &expected[..]),
                    Rot6dConvention::Columns => (&step[3..9], &expected[..]),
                };
                for (a, b) in ours.iter().zip(theirs) {
                    // f32 action vectors: the reference is f64.
                    assert!((f64::from(*a) - b).abs() < 1e-6, "{key} step {i}: {a} vs {b}");
                }
            }
        }
        // Position and rotation vector: UMI's 6-D pose of the relative chunk.
        let spec = ChunkSpec {
            horizon: 5,
            rotation: RotationOut::AxisAngle,
            ..ChunkSpec::default()
        };
        let chunk = relative_chunk(&with_base, 0, &spec).unwrap();
        assert_eq!(chunk.dim, 7);
        for (i, expected) in case["relative_pose6d"].as_array().unwrap().iter().enumerate() {
            for (a, b) in chunk.step(i + 1)[..6].iter().zip(floats(expected)) {
                assert!((f64::from(*a) - b).abs() < 1e-6, "pose6d step {i}: {a} vs {b}");
            }
        }
        // Back to absolute (UMI's eval transform, backward=True).
        for (k, expected) in case["absolute_back_mat"].as_array().unwrap().iter().enumerate() {
            let rel = relative_pose(&base, &frames[k][0].base_from_ee.unwrap());
            let back = absolute_pose(&base, &rel).to_homogeneous();
            for (r, row) in expected.as_array().unwrap().iter().enumerate() {
                for (c, v) in floats(row).iter().enumerate() {
                    assert!((back[(r, c)] - v).abs() < 1e-9);
                }
            }
        }
        // Gram-Schmidt of unnormalised 6-D vectors (UMI's rot6d_to_mat), both conventions.
        let d6: [f64; 6] = floats(&case["d6"]).try_into().unwrap();
        for (convention, key) in [
            (Rot6dConvention::Rows, "rot6d_to_mat_rows"),
            (Rot6dConvention::Columns, "rot6d_to_mat_columns"),
        ] {
            let ours = rotation_from_rot6d(d6, convention).unwrap();
            for (r, row) in case[key].as_array().unwrap().iter().enumerate() {
                for (c, v) in floats(row).iter().enumerate() {
                    assert!((ours[(r, c)] - v).abs() < 1e-9, "{key}");
                }
            }
        }
    }
}
