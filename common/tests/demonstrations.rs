//! Demonstration files (`ppo.demonstrations`): a round trip is exact, and garbage, truncated,
//! inconsistent or oversized files are refused with a reason, before anything is trained on
//! them.

use std::sync::Arc;

use roverfly_common::env::{Env, EnvConfig, ObsLayout};
use roverfly_common::policy::{DemonstrationError, Demonstrations, MAX_DEMONSTRATION_BYTES};

/// Three rows of real observations of the paper profile, with actions inside [−1, 1].
fn demos() -> Demonstrations {
    let mut env = Env::new(Arc::new(EnvConfig::paper()), 1, 0).expect("env");
    let mut obs = vec![0.0f32; env.obs_dim()];
    env.reset(&mut obs).expect("reset");
    let mut d = Demonstrations::new(&EnvConfig::paper(), "test rows");
    for k in 0..3 {
        let a = [-1.0, 0.25 * k as f32, 1.0, -0.5];
        d.push(&obs, &a).expect("row");
        env.step(&a, &mut obs).expect("step");
    }
    d
}

fn refused(bytes: &[u8]) -> String {
    match Demonstrations::from_bytes(bytes) {
        Ok(_) => panic!("accepted"),
        Err(e) => e.to_string(),
    }
}

/// Replaces the JSON header of a safetensors document (keeping its tensor data).
fn with_header(bytes: &[u8], edit: impl Fn(&str) -> String) -> Vec<u8> {
    let n = u64::from_le_bytes(bytes[..8].try_into().expect("len")) as usize;
    let header = std::str::from_utf8(&bytes[8..8 + n]).expect("utf8");
    let mut h = edit(header).into_bytes();
    while !h.len().is_multiple_of(8) {
        h.push(b' ');
    }
    let mut out = (h.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(&h);
    out.extend_from_slice(&bytes[8 + n..]);
    out
}

#[test]
fn a_round_trip_is_exact() {
    let d = demos();
    assert_eq!(d.rows(), 3);
    let bytes = d.to_bytes().expect("bytes");
    let back = Demonstrations::from_bytes(&bytes).expect("parse");
    assert_eq!(back, d);
    // The same rows make the same file.
    assert_eq!(back.to_bytes().expect("bytes"), bytes);
    let dir = std::env::temp_dir().join(format!("roverfly-demos-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let file = dir.join("d.safetensors");
    std::fs::write(&file, &bytes).expect("write");
    assert_eq!(Demonstrations::read(&file).expect("read"), d);
    // Compressed: the same rows, in a smaller file.
    let gz = dir.join("d.safetensors.gz");
    d.write(&gz).expect("write gz");
    assert!(std::fs::metadata(&gz).expect("gz").len() < bytes.len() as u64);
    assert_eq!(Demonstrations::read(&gz).expect("read gz"), d);
    // An uncompressed document under a .gz name is not gzip.
    std::fs::write(&gz, &bytes).expect("write");
    let e = Demonstrations::read(&gz).expect_err("not gzip");
    assert!(e.to_string().contains("d.safetensors.gz"), "{e}");
    d.check_layout(&EnvConfig::paper().layout())
        .expect("paper layout");
    d.check_env(&EnvConfig::paper()).expect("paper environment");
    // The same layout, but the action means something else there.
    let mut other_action = EnvConfig::paper();
    other_action.action.filter_cutoff_hz = Some(10.0);
    assert_eq!(other_action.layout(), d.layout().clone());
    let e = d.check_env(&other_action).expect_err("another action");
    assert!(e.to_string().contains("[env.action]"), "{e}");
    // Rows of another environment do not join these.
    let mut mixed = d.clone();
    let e = mixed
        .extend(&Demonstrations::new(&other_action, "other"))
        .expect_err("another environment");
    assert!(e.to_string().contains("another environment"), "{e}");
    mixed.extend(&d).expect("the same environment");
    assert_eq!(mixed.rows(), 6);
    assert_eq!(mixed.row(5), d.row(2));
    assert_eq!(mixed.row(6), None);
    assert_ne!(mixed.digest().expect("digest"), d.digest().expect("digest"));
    assert_eq!(back.digest().expect("digest"), d.digest().expect("digest"));
    // Rows from no environment match only by layout.
    let bare = Demonstrations::with_layout(d.layout().clone(), "bare");
    bare.check_layout(d.layout()).expect("layout");
    assert!(bare.check_env(&EnvConfig::paper()).is_err());
    let other = ObsLayout::new(1, 10, 4);
    let e = d.check_layout(&other).expect_err("another layout");
    assert!(e.to_string().contains("layout"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn rows_that_could_not_be_read_back_are_refused_when_pushed() {
    let mut d = demos();
    let obs = d.observations()[..d.layout().dim].to_vec();
    for (o, a, what) in [
        (obs.clone(), vec![0.0; 3], "action entries"),
        (obs[1..].to_vec(), vec![0.0; 4], "observation"),
        (obs.clone(), vec![0.0, 1.5, 0.0, 0.0], "outside [-1, 1]"),
        (
            obs.clone(),
            vec![0.0, f32::NAN, 0.0, 0.0],
            "outside [-1, 1]",
        ),
    ] {
        let e = d.push(&o, &a).expect_err(what);
        assert!(e.to_string().contains(what), "{what}: {e}");
    }
    let mut bad = obs;
    bad[7] = f32::INFINITY;
    let e = d.push(&bad, &[0.0; 4]).expect_err("inf");
    assert!(e.to_string().contains("entry 7 is not finite"), "{e}");
    assert_eq!(d.rows(), 3, "nothing refused was kept");
}

#[test]
fn garbage_truncated_and_inconsistent_documents_are_refused_by_name() {
    let d = demos();
    let bytes = d.to_bytes().expect("bytes");
    assert!(refused(b"not a safetensors file at all").contains("not a demonstration file"));
    assert!(refused(&bytes[..bytes.len() - 5]).contains("not a demonstration file"));
    // A policy snapshot is a safetensors document too, but not this one.
    let e = refused(&with_header(&bytes, |h| {
        h.replace("roverfly-demonstrations", "roverfly-policy")
    }));
    assert!(e.contains("`format`"), "{e}");
    let e = refused(&with_header(&bytes, |h| {
        h.replace("\"format_version\":\"1\"", "\"format_version\":\"9\"")
    }));
    assert!(e.contains("format_version"), "{e}");
    // The declared row count must be the tensors'.
    let e = refused(&with_header(&bytes, |h| {
        h.replace("\"rows\":\"3\"", "\"rows\":\"4\"")
    }));
    assert!(e.contains("`observations`"), "{e}");
    // A layout whose sizes overflow the block arithmetic is refused, not a panic.
    let e = refused(&with_header(&bytes, |h| {
        h.replacen(
            "\"obs_layout\":\"{\\\"history\\\":5",
            "\"obs_layout\":\"{\\\"history\\\":18446744073709551615",
            1,
        )
    }));
    assert!(e.contains("obs_layout"), "{e}");
    // A row count written otherwise than as a plain count.
    let e = refused(&with_header(&bytes, |h| {
        h.replace("\"rows\":\"3\"", "\"rows\":\"03\"")
    }));
    assert!(e.contains("`rows`"), "{e}");
    // A layout whose blocks do not add up.
    let e = refused(&with_header(&bytes, |h| {
        h.replacen("\\\"dim\\\":", "\\\"dim\\\":1", 1)
    }));
    assert!(e.contains("obs_layout"), "{e}");
    // A non-finite observation or an action out of range in the data itself.
    let (n, header) = safetensors::SafeTensors::read_metadata(&bytes).expect("header");
    let data = 8 + n;
    let at = |name: &str, entry: usize| data + header.tensors()[name].data_offsets.0 + 4 * entry;
    let mut nan = bytes.clone();
    let k = at("observations", d.layout().dim + 5);
    nan[k..k + 4].copy_from_slice(&f32::NAN.to_le_bytes());
    let e = refused(&nan);
    assert!(
        e.contains("row 1: observation entry 5 is not finite"),
        "{e}"
    );
    let mut wide = bytes.clone();
    let k = at("actions", 2 * 4 + 3);
    wide[k..k + 4].copy_from_slice(&1.5f32.to_le_bytes());
    let e = refused(&wide);
    assert!(e.contains("row 2: action entry 3 = 1.5"), "{e}");
}

#[test]
fn an_oversized_file_is_refused_before_it_is_read() {
    let dir = std::env::temp_dir().join(format!("roverfly-demos-big-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let file = dir.join("big.safetensors");
    // A sparse file: no disk, and no read, as the size alone refuses it.
    let f = std::fs::File::create(&file).expect("create");
    f.set_len(MAX_DEMONSTRATION_BYTES + 1).expect("set_len");
    match Demonstrations::read(&file) {
        Err(DemonstrationError::TooLarge { bytes, .. }) => {
            assert_eq!(bytes, Some(MAX_DEMONSTRATION_BYTES + 1));
        }
        other => panic!("{other:?}"),
    }
    let missing = dir.join("missing.safetensors");
    let e = Demonstrations::read(&missing).expect_err("missing");
    assert!(e.to_string().contains("missing.safetensors"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn merged_files_hold_every_row_in_order_and_foreign_or_clobbering_merges_are_refused() {
    let dir = std::env::temp_dir().join(format!("roverfly-demos-merge-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let a = demos();
    let mut b = Demonstrations::new(&EnvConfig::paper(), "other rows");
    let (o, _) = a.row(1).expect("row");
    b.push(o, &[0.5, 0.5, -0.5, -0.5]).expect("row");
    let (fa, fb) = (dir.join("a.safetensors.gz"), dir.join("b.safetensors"));
    a.write(&fa).expect("write a");
    b.write(&fb).expect("write b");
    let out = dir.join("ab.safetensors.gz");
    let m =
        Demonstrations::merge_files(&[fa.clone(), fb.clone(), fa.clone()], &out).expect("merge");
    assert_eq!(m.rows(), 7);
    assert_eq!(Demonstrations::read(&out).expect("read back"), m);
    for i in 0..3 {
        assert_eq!(m.row(i), a.row(i));
        assert_eq!(m.row(4 + i), a.row(i));
    }
    assert_eq!(m.row(3), b.row(0));
    assert!(m.source().contains("a.safetensors.gz"), "{}", m.source());

    // Recorded under another contract: refused by the file's name, nothing written.
    let mut env = Env::new(Arc::new(EnvConfig::reference()), 1, 0).expect("env");
    let mut obs = vec![0.0f32; env.obs_dim()];
    env.reset(&mut obs).expect("reset");
    let mut r = Demonstrations::new(&EnvConfig::reference(), "reference rows");
    r.push(&obs, &vec![0.0; env.action_dim()]).expect("row");
    let fr = dir.join("r.safetensors");
    r.write(&fr).expect("write r");
    let bad = dir.join("bad.safetensors");
    let e = Demonstrations::merge_files(&[fa.clone(), fr.clone()], &bad).expect_err("foreign");
    assert!(e.to_string().contains("r.safetensors"), "{e}");
    assert!(!bad.exists());

    // The output may not be an input (spelled another way too); the input is unchanged.
    let before = std::fs::read(&fa).expect("read a");
    let alias = dir.join(".").join("a.safetensors.gz");
    let e = Demonstrations::merge_files(&[fb.clone(), fa.clone()], &alias).expect_err("clobber");
    assert!(e.to_string().contains("also an input"), "{e}");
    assert_eq!(std::fs::read(&fa).expect("read a"), before);
    // One file is not a merge; a missing one is named.
    assert!(Demonstrations::merge_files(std::slice::from_ref(&fa), &bad).is_err());
    let e = Demonstrations::merge_files(&[fa.clone(), dir.join("missing.safetensors")], &bad)
        .expect_err("missing");
    assert!(e.to_string().contains("missing.safetensors"), "{e}");
    assert!(!bad.exists());

    // Too large: refused as soon as the rows read pass the bound, before the next input is
    // read (a missing third file would otherwise be the error), and when only the whole
    // document would pass it.
    let rows_bytes = |d: &Demonstrations| {
        let (o, a) = d.row(0).expect("row");
        (4 * (o.len() + a.len()) * d.rows()) as u64
    };
    let two = rows_bytes(&a) + rows_bytes(&b);
    let e = Demonstrations::merge_files_within(
        &[fa.clone(), fb.clone(), dir.join("missing.safetensors")],
        &bad,
        two - 1,
    )
    .expect_err("too large");
    assert!(
        matches!(e, DemonstrationError::TooLarge { bytes: Some(n), .. } if n == two),
        "{e}"
    );
    let e = Demonstrations::merge_files_within(&[fa.clone(), fb.clone()], &bad, two)
        .expect_err("the document's header passes the bound");
    assert!(matches!(e, DemonstrationError::TooLarge { .. }), "{e}");
    assert!(!bad.exists());
    assert_eq!(
        Demonstrations::merge_files_within(&[fa, fb], &out, 1 << 20)
            .expect("within")
            .rows(),
        4
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// Rows recorded with a long history serve a policy that reads a shorter one: cut to H they
/// are, to the bit and down to their contract, the rows an environment built with H records
/// on the same flight, and a learner's `for_env` cuts them itself; a longer history than the
/// recorded one is refused by name.
#[test]
fn rows_cut_to_a_shorter_history_are_the_rows_recorded_with_it() {
    let with = |h: usize| {
        let mut cfg = EnvConfig::paper();
        cfg.observation.history = h;
        cfg
    };
    let record = |h: usize| {
        let cfg = with(h);
        let mut env = Env::new(Arc::new(cfg.clone()), 3, 1).expect("env");
        let mut obs = vec![0.0f32; env.obs_dim()];
        env.reset(&mut obs).expect("reset");
        let mut d = Demonstrations::new(&cfg, "flight");
        for k in 0..12 {
            let a = [0.1 * (k % 5) as f32 - 0.2, 0.05 * k as f32 - 0.3, 0.2, -0.1];
            d.push(&obs, &a).expect("row");
            env.step(&a, &mut obs).expect("step");
        }
        d
    };
    let long = record(5);
    for h in [1, 2, 5] {
        let cut = long.with_history(h).expect("a shorter history");
        assert_eq!(cut, record(h), "H {h}");
        assert_eq!(cut.layout(), &with(h).layout());
        cut.check_env(&with(h)).expect("its environment's contract");
        assert_eq!(long.clone().for_env(&with(h)).expect("for_env"), cut);
    }
    // At H = 0 the states are the same; the sensor noise is drawn apart (see `ObsLayout::
    // project_history`), so only the layout and contract are compared.
    let zero = long.clone().for_env(&with(0)).expect("for_env at H 0");
    assert_eq!(zero.layout(), &with(0).layout());
    assert_eq!(zero.rows(), long.rows());
    assert_eq!(zero.actions(), long.actions());
    let e = long
        .with_history(6)
        .expect_err("a longer history")
        .to_string();
    assert!(e.contains("H 5") && e.contains("--record-history 6"), "{e}");
    let e = long
        .clone()
        .for_env(&with(10))
        .expect_err("H 10")
        .to_string();
    assert!(e.contains("--record-history 10"), "{e}");
    let mut other = with(2);
    other.observation.preview = 3;
    assert!(long.for_env(&other).is_err(), "another preview is refused");
}

/// Files recorded with different histories are imitated together by a policy whose history
/// none of them is shorter than: each is cut as it is read (the learner's path), in order, to
/// the rows joining and then cutting gives where the histories agree; a file recorded with a
/// shorter history than the policy's, or in another environment, is refused by its name.
#[test]
fn files_recorded_with_different_histories_are_joined_cut_to_the_policys() {
    let dir = std::env::temp_dir().join(format!("roverfly-demos-hist-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let with = |h: usize| {
        let mut cfg = EnvConfig::paper();
        cfg.observation.history = h;
        cfg
    };
    let record = |h: usize, seed: u64| {
        let cfg = with(h);
        let mut env = Env::new(Arc::new(cfg.clone()), seed, 0).expect("env");
        let mut obs = vec![0.0f32; env.obs_dim()];
        env.reset(&mut obs).expect("reset");
        let mut d = Demonstrations::new(&cfg, &format!("flight {seed} at H {h}"));
        for k in 0..6 {
            let a = [0.1 * k as f32 - 0.2, 0.05, -0.3, 0.2];
            d.push(&obs, &a).expect("row");
            env.step(&a, &mut obs).expect("step");
        }
        d
    };
    let (five, one) = (record(5, 3), record(1, 4));
    let (f5, f1) = (dir.join("h5.safetensors.gz"), dir.join("h1.safetensors"));
    five.write(&f5).expect("write");
    one.write(&f1).expect("write");
    let files = [f5.clone(), f1.clone(), f5.clone()];
    // `read_joined` refuses the mix; cut as read, the three files serve an H = 1 policy.
    assert!(Demonstrations::read_joined(&files, MAX_DEMONSTRATION_BYTES).is_err());
    let (d, recorded) =
        Demonstrations::read_joined_for_env(&files, MAX_DEMONSTRATION_BYTES, &with(1))
            .expect("a mix of H 5 and H 1 for H 1");
    assert_eq!(recorded, vec![5, 1, 5]);
    assert_eq!(d.layout(), &with(1).layout());
    d.check_env(&with(1)).expect("the policy's contract");
    let cut = five.with_history(1).expect("cut");
    assert_eq!(d.rows(), 18);
    for i in 0..6 {
        assert_eq!(d.row(i), cut.row(i));
        assert_eq!(d.row(6 + i), one.row(i));
        assert_eq!(d.row(12 + i), cut.row(i));
    }
    // Where the files agree, the rows and their digest are those of joining, then cutting.
    let same = [f5.clone(), f5.clone()];
    let (a, _) = Demonstrations::read_joined_for_env(&same, MAX_DEMONSTRATION_BYTES, &with(1))
        .expect("same");
    let b = Demonstrations::read_joined(&same, MAX_DEMONSTRATION_BYTES)
        .expect("joined")
        .for_env(&with(1))
        .expect("cut");
    assert_eq!(a, b);
    assert_eq!(a.digest().expect("digest"), b.digest().expect("digest"));
    // An H = 5 policy cannot use the H = 1 file: refused by its name, with the way out.
    let e = Demonstrations::read_joined_for_env(&files, MAX_DEMONSTRATION_BYTES, &with(5))
        .expect_err("H 1 rows for an H 5 policy")
        .to_string();
    assert!(
        e.contains("h1.safetensors") && e.contains("--record-history 5"),
        "{e}"
    );
    // Another environment, and too many rows, are refused as `read_joined` refuses them.
    let mut other = with(1);
    other.observation.preview = 3;
    let e = Demonstrations::read_joined_for_env(&files, MAX_DEMONSTRATION_BYTES, &other)
        .expect_err("another preview")
        .to_string();
    assert!(e.contains("h5.safetensors"), "{e}");
    let e = Demonstrations::read_joined_for_env(&files, 100, &with(1)).expect_err("too large");
    assert!(matches!(e, DemonstrationError::TooLarge { .. }), "{e}");
    assert!(Demonstrations::read_joined_for_env(&[], MAX_DEMONSTRATION_BYTES, &with(1)).is_err());
    std::fs::remove_dir_all(&dir).ok();
}
