//! Contrastive pairs with noise augmentation: what CPM training consumes.
//!
//! A sample is an observation `O_t` (the `n_obs_steps` window of images, force fields and
//! absolute state ending at frame `t`) and the relative action chunk `A_t` starting at `t`:
//! the positive pair. Negatives come from the same episode at other time steps: a batch is
//! made of *groups*, each holding `group_size` time steps of one episode spaced `g` frames
//! apart (`g ~ U{min_dt..=max_dt}` per episode and epoch), so that every off-diagonal entry
//! of a group's block of the InfoNCE matrix is a hard temporal negative `(O_{t+dt}, A_t)` or
//! `(O_t, A_{t+dt})`; the rest of the batch gives the usual in-batch negatives. Each sample
//! also carries one explicit `A_{t+dt}` with `|dt|` in `[min_dt, max_dt]`.
//!
//! Every random quantity is a pure function of (seed, epoch, global sample index) through
//! Philox ([`DrawKey`]): a batch has the same bytes whatever the thread count or the world
//! size, and the shards of the `world` ranks partition an epoch exactly.
//!
//! The planning half ([`plan_epoch`], [`shard_batches`]) is sans-IO; [`PairSampler`] reads
//! the rows a batch needs from a [`Snapshot`] and assembles an Arrow [`RecordBatch`] in the
//! schema of [`PairSampler::schema`] (documented in docs/FORMAT.md, "Pair batches").

mod columns;
mod plan;
mod sampler;
mod spec;

pub use columns::{PairLayout, resize_rgb};
pub use plan::{EpochPlan, PlannedSample, plan_epoch, shard_batches};
pub use sampler::PairSampler;
pub use spec::{
    ActionSpace, EmbeddingChoice, EmbeddingShape, EpisodeFilter, FlowTime, Holdout, NoiseMode, NoiseSpec, PairSpec,
    SplitPart,
};

#[cfg(test)]
mod tests {
    use super::*;
    use crate::error::TransformError;
    use proptest::prelude::*;
    use std::collections::BTreeMap;
    use touchline_store::{CollectionSystem, EpisodeId, EpisodeRecord};

    fn spec(batch_size: usize, group_size: usize, min_dt: usize, max_dt: usize) -> PairSpec {
        PairSpec {
            seed: 11,
            batch_size,
            group_size,
            min_dt,
            max_dt,
            ..PairSpec::default()
        }
    }

    fn lengths_to_anchors(lengths: &[usize]) -> Vec<Vec<u32>> {
        lengths.iter().map(|&l| (0..l as u32).collect()).collect()
    }

    #[test]
    fn groups_hold_one_episode_spaced_by_a_constant_gap() {
        let anchors = lengths_to_anchors(&[200, 150, 7]);
        let plan = plan_epoch(&anchors, &spec(16, 4, 5, 9), 3).unwrap();
        let mut groups: BTreeMap<u32, Vec<PlannedSample>> = BTreeMap::new();
        for s in &plan.samples {
            groups.entry(s.group).or_default().push(*s);
        }
        let mut full_seen_after_tail = false;
        let mut tail_started = false;
        for members in groups.values() {
            assert!(
                members.iter().all(|m| m.episode == members[0].episode),
                "one episode per group"
            );
            if members.len() < 4 {
                tail_started = true;
            } else if tail_started {
                full_seen_after_tail = true;
            }
            // A group is one residue class: all frames the same gap g in 5..=9 apart
            // (a rotated class wraps around once, by a multiple of g).
            let mut frames: Vec<i64> = members.iter().map(|m| i64::from(m.frame)).collect();
            frames.sort_unstable();
            let diffs: Vec<i64> = frames.windows(2).map(|w| w[1] - w[0]).collect();
            if let Some(&g) = diffs.iter().min() {
                assert!((5..=9).contains(&g), "{diffs:?}");
                assert!(diffs.iter().all(|d| d % g == 0), "{diffs:?}");
            }
        }
        assert!(!full_seen_after_tail, "tail groups come after every full group");
        // A 7-frame episode with groups of 4 cannot hold a group spaced 5 apart: its groups
        // are shortened (and it is reported), never spaced closer than min_dt.
        let short: Vec<u32> = plan
            .samples
            .iter()
            .filter(|s| s.episode == 2)
            .map(|s| s.frame)
            .collect();
        assert_eq!(short.len(), 7);
        assert_eq!(plan.shortened, vec![2]);
    }

    proptest! {
        #[test]
        fn no_two_time_steps_of_a_group_are_closer_than_min_dt(
            lengths in proptest::collection::vec(1usize..80, 1..6),
            group in 2usize..9,
            min_dt in 1usize..12,
            extra in 0usize..6,
        ) {
            // The old planner clamped the spacing to len / group_size (down to 1 frame) and
            // let groups run across residue classes.
            let plan = plan_epoch(&lengths_to_anchors(&lengths), &spec(8, group, min_dt, min_dt + extra), 0).unwrap();
            let mut groups: BTreeMap<u32, Vec<u32>> = BTreeMap::new();
            for s in &plan.samples {
                groups.entry(s.group).or_default().push(s.frame);
            }
            for frames in groups.values() {
                for (i, a) in frames.iter().enumerate() {
                    for b in &frames[i + 1..] {
                        prop_assert!(a.abs_diff(*b) as usize >= min_dt, "{frames:?} min_dt {min_dt}");
                    }
                }
            }
        }
    }

    #[test]
    fn failed_attempts_are_left_out_unless_asked_for() {
        let mut episode = EpisodeRecord {
            id: EpisodeId::new("e").unwrap(),
            system: CollectionSystem::SlamUmi,
            task: "cup".into(),
            operator: None,
            source_sha256: String::new(),
            source_name: String::new(),
            fps: 30.0,
            frame_count: 10,
            duration_s: 0.3,
            arms: 1,
            valid: true,
            invalid_reason: None,
            success: Some(false),
            joint_names: Vec::new(),
            force_sensors: Vec::new(),
            media_streams: Vec::new(),
            quality: None,
            joint_quality: None,
            robot_type: None,
            recorded_state_names: None,
            recorded_action_names: None,
            tags: Vec::new(),
        };
        let filter = EpisodeFilter::default();
        assert!(
            !filter.admits(&episode, None),
            "a failed attempt is not an expert demonstration"
        );
        assert!(
            EpisodeFilter {
                include_failed: true,
                ..EpisodeFilter::default()
            }
            .admits(&episode, None)
        );
        episode.success = None; // the source does not say: kept
        assert!(filter.admits(&episode, None));
        episode.success = Some(true);
        assert!(filter.admits(&episode, None));
        // A split: named episodes only, or all but the named ones.
        let named = |ids: Vec<EpisodeId>, exclude_ids: Vec<EpisodeId>| EpisodeFilter {
            ids,
            exclude_ids,
            ..EpisodeFilter::default()
        };
        let other = EpisodeId::new("someone-else").unwrap();
        assert!(named(vec![episode.id.clone()], Vec::new()).admits(&episode, None));
        assert!(!named(vec![other.clone()], Vec::new()).admits(&episode, None));
        assert!(!named(Vec::new(), vec![episode.id.clone()]).admits(&episode, None));
        assert!(named(Vec::new(), vec![other]).admits(&episode, None));
        // A hold-out splits the admitted episodes in two disjoint parts that cover them all.
        for count in 0..25 {
            for fraction in [0.1, 0.25, 0.5, 0.9] {
                let side = |part| {
                    let holdout = Holdout { fraction, part };
                    (0..count).filter(|i| holdout.keeps(*i, count)).collect::<Vec<_>>()
                };
                let (train, validation) = (side(SplitPart::Train), side(SplitPart::Validation));
                assert_eq!(train.len() + validation.len(), count);
                assert!(train.iter().all(|i| !validation.contains(i)));
                if count >= 2 {
                    assert!(!validation.is_empty() && !train.is_empty(), "{count} {fraction}");
                } else {
                    assert!(validation.is_empty());
                }
            }
        }
        let every_tenth = Holdout {
            fraction: 0.1,
            part: SplitPart::Validation,
        };
        assert_eq!(
            (0..30).filter(|i| every_tenth.keeps(*i, 30)).collect::<Vec<_>>(),
            [0, 10, 20]
        );
    }

    #[test]
    fn bad_specs_and_shards_are_errors() {
        assert!(plan_epoch(&[], &spec(0, 1, 1, 1), 0).is_err());
        assert!(plan_epoch(&[], &spec(4, 1, 3, 2), 0).is_err());
        assert!(matches!(
            shard_batches(10, 4, 2, 2, false),
            Err(TransformError::InvalidInput { field: "shard", .. })
        ));
        let mut noisy = spec(4, 1, 1, 1);
        noisy.noise.max_fraction = 1.5;
        assert!(noisy.check().is_err());
        let mut huge = spec(4, 1, 1, 1);
        huge.chunk.horizon = 1 << 40;
        let err = huge.check().unwrap_err();
        assert!(err.to_string().contains("horizon <= 1024"), "{err}");
        let mut wide = spec(4, 1, 1, 1);
        wide.image_side = Some(100_000);
        assert!(wide.check().is_err());
    }

    #[test]
    fn the_noised_fraction_ramps_like_dynaguide_by_default() {
        // train_dynaguide.py: chance_of_mask = min(0.5, i / num_epochs).
        let noise = NoiseSpec {
            epochs: 10,
            ..NoiseSpec::default()
        };
        assert_eq!(noise.fraction(0), 0.0);
        assert!((noise.fraction(3) - 0.3).abs() < 1e-12);
        assert_eq!(noise.fraction(5), 0.5);
        assert_eq!(noise.fraction(99), 0.5);
        // The default ramps too (the old default noised half of epoch 0).
        assert_eq!(NoiseSpec::default().fraction(0), 0.0);
        assert!((NoiseSpec::default().fraction(10) - 0.1).abs() < 1e-12);
        let flat = NoiseSpec {
            epochs: 0,
            ..NoiseSpec::default()
        };
        assert_eq!(flat.fraction(0), 0.5);
    }

    proptest! {
        #[test]
        fn every_anchor_is_planned_exactly_once_and_plans_are_pure(
            lengths in proptest::collection::vec(0usize..120, 1..8),
            group in 1usize..9,
            min_dt in 1usize..6,
            extra in 0usize..10,
            epoch in 0u32..5,
        ) {
            let anchors = lengths_to_anchors(&lengths);
            let s = spec(8, group, min_dt, min_dt + extra);
            let plan = plan_epoch(&anchors, &s, epoch).unwrap();
            prop_assert_eq!(&plan, &plan_epoch(&anchors, &s, epoch).unwrap());
            let mut seen: Vec<(u32, u32)> = plan.samples.iter().map(|p| (p.episode, p.frame)).collect();
            seen.sort_unstable();
            let expected: Vec<(u32, u32)> = lengths
                .iter()
                .enumerate()
                .flat_map(|(e, &l)| (0..l as u32).map(move |f| (e as u32, f)))
                .collect();
            prop_assert_eq!(seen, expected);
        }

        #[test]
        fn shards_partition_an_epoch(samples in 0usize..500, batch in 1usize..40, world in 1usize..6) {
            let mut covered = Vec::new();
            for rank in 0..world {
                for range in shard_batches(samples, batch, rank, world, false).unwrap() {
                    prop_assert!(range.len() <= batch && !range.is_empty());
                    covered.extend(range);
                }
            }
            covered.sort_unstable();
            prop_assert_eq!(covered, (0..samples).collect::<Vec<_>>());

            let counts: Vec<usize> = (0..world)
                .map(|rank| shard_batches(samples, batch, rank, world, true).unwrap().len())
                .collect();
            prop_assert!(counts.iter().all(|&c| c == counts[0]), "{:?}", counts);
            prop_assert_eq!(counts[0], samples / batch / world);
            for rank in 0..world {
                for range in shard_batches(samples, batch, rank, world, true).unwrap() {
                    prop_assert_eq!(range.len(), batch);
                }
            }
        }
    }

    #[test]
    fn resize_is_the_triangle_filter_within_a_grey_level() {
        // A 96 x 72 gradient with texture, down to 32 and up to 128.
        let (w, h) = (96u32, 72u32);
        let pixels: Vec<u8> = (0..w * h * 3)
            .map(|i| ((i / 3 % w) * 2 + (i / 3 / w) * 3 + (i % 3) * 40 + (i * 7919 % 13)) as u8)
            .collect();
        for side in [32u32, 128] {
            let ours = resize_rgb(&pixels, w, h, side).unwrap();
            let image = image::RgbImage::from_raw(w, h, pixels.clone()).unwrap();
            let theirs = image::imageops::resize(&image, side, side, image::imageops::FilterType::Triangle).into_raw();
            assert_eq!(ours.len(), theirs.len());
            let worst = ours.iter().zip(&theirs).map(|(a, b)| a.abs_diff(*b)).max().unwrap();
            assert!(worst <= 1, "side {side}: differs by {worst} grey levels");
        }
        assert_eq!(resize_rgb(&pixels, w, h, 0), None);
        assert_eq!(resize_rgb(&pixels[1..], w, h, 32), None);
        assert_eq!(
            resize_rgb(&pixels[..(32 * 32 * 3)], 32, 32, 32).unwrap(),
            pixels[..(32 * 32 * 3)]
        );
    }
}
