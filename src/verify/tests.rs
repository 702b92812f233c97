use super::compare::{compare, frame_output, stack_outputs};
use super::*;
use crate::frame::PixelFormat;

fn spec(count: usize) -> RandomSpec {
    RandomSpec {
        count,
        seed: 7,
        sizes: RandomSpec::DEFAULT_SIZES.to_vec(),
        formats: vec![PixelFormat::Gray8, PixelFormat::Gray16, PixelFormat::Rgb8],
    }
}

fn cpu_result(case: &Case) -> StackResult {
    let mut s = Stacker::new(case.config, Backend::Cpu).unwrap();
    sweep(&mut s, case).unwrap()
}

/// One changed sample is one mismatch naming its pixel and both values.
#[test]
fn one_changed_pixel_is_reported_with_both_values() {
    let f = Frame::rgb8(5, 4, (0..60).collect()).unwrap();
    let mut g = f.clone();
    perturb(&mut g);
    let (c, o) = (
        frame_output("aif".into(), f.view()),
        frame_output("aif".into(), g.view()),
    );
    let d = compare(&c, &o, None).expect("a difference");
    assert_eq!(d.mismatch.count, 1);
    let p = &d.mismatch.first[0];
    assert_eq!((p.x, p.y), (2, 2));
    assert_eq!(p.cpu, vec![36.0, 37.0, 38.0]);
    assert_eq!(p.gpu, vec![37.0, 37.0, 38.0]);
    assert_eq!(d.mask.iter().filter(|&&m| m).count(), 1);
    assert!(d
        .mismatch
        .to_string()
        .contains("(x=2, y=2): cpu [36, 37, 38], gpu [37, 37, 38]"));
    assert!(compare(&c, &c, None).is_none());
    // Another size is a mismatch of every pixel, not a panic.
    let small = Frame::rgb8(4, 4, vec![0; 48]).unwrap();
    let d = compare(&c, &frame_output("aif".into(), small.view()), None).unwrap();
    assert!(d.mismatch.note.is_some() && d.mismatch.count == 20);
}

/// Floats within the stated tolerances pass, beyond them fail; integers
/// never have one.
#[test]
fn float_outputs_use_the_stated_tolerances() {
    let case = random_case(&spec(1), 3).unwrap();
    let cpu = cpu_result(&case);
    let d = case.config.plane_um();
    let frames = case.frames.to_vec();
    let mut near = cpu.clone();
    near.depth_um[0] += 0.5 * tolerance::DEPTH_PLANES * d;
    near.confidence[0] += 0.5 * tolerance::CONFIDENCE;
    assert!(compare_stacks(&cpu, &near, &case.config, &frames).is_empty());
    let mut far = cpu.clone();
    far.depth_um[0] += 0.1 * d;
    far.confidence[0] += 4.0 * tolerance::CONFIDENCE;
    far.peak[1] += 1;
    let names: Vec<String> = compare_stacks(&cpu, &far, &case.config, &frames)
        .into_iter()
        .map(|d| d.mismatch.output)
        .collect();
    assert_eq!(names, ["peak", "depth_um", "confidence"]);
    assert_eq!(stack_outputs(&cpu).len(), 6);
}

/// The random cases are deterministic and, over a few dozen, cover every
/// stage, N = 1, banding, the partial order with a second push, and stay
/// within the work budget.
#[test]
fn random_cases_cover_the_stages_and_stay_small() {
    let s = spec(60);
    let mut seen = std::collections::BTreeSet::new();
    for i in 0..s.count {
        let c = random_case(&s, i).unwrap();
        let again = random_case(&s, i).unwrap();
        assert_eq!(c.name, again.name);
        assert_eq!(c.frames[..], again.frames[..]);
        let n = c.config.planes;
        assert!(
            c.config.pixels() * n <= PIXEL_FRAMES.max(c.config.pixels()),
            "{}",
            c.name
        );
        assert_eq!(c.frames.len(), n);
        if c.stage != Stage::Stack {
            assert_eq!(c.warps.len(), n, "{}", c.name);
        }
        seen.insert(c.stage.name().to_string());
        for tag in [
            "-n1-",
            "-banded",
            "-partial-",
            "-ties",
            "-flat-saturated",
            "-simulated",
            "-duplicated",
        ] {
            if c.name.contains(tag) {
                seen.insert(tag.to_string());
            }
        }
    }
    assert_eq!(seen.len(), 10, "{seen:?}");
    let bad = RandomSpec {
        sizes: vec![0],
        ..spec(1)
    };
    assert!(bad.validate().is_err());
}

/// The user's frames: every push order and measure, banded, the warp;
/// frames of two sizes are an error.
#[test]
fn frame_cases_cover_orders_measures_and_the_warp() {
    let frames: Vec<Frame> = (0..4u8)
        .map(|k| Frame::gray8(9, 7, (0..63).map(|i| i * k).collect()).unwrap())
        .collect();
    let cases = frame_cases(frames.clone()).unwrap();
    let names: Vec<&str> = cases.iter().map(|c| c.name.as_str()).collect();
    assert!(names.contains(&"frames-stack-iqm-partial"), "{names:?}");
    assert!(names.contains(&"frames-stack-variance-up"), "{names:?}");
    assert!(names.contains(&"frames-warped-stack-iqm-up"), "{names:?}");
    assert!(cases.iter().any(|c| c.banded));
    let mut other = frames;
    other.push(Frame::gray8(8, 7, vec![0; 56]).unwrap());
    assert!(matches!(
        frame_cases(other),
        Err(Error::SizeMismatch { .. })
    ));
    assert!(matches!(frame_cases(Vec::new()), Err(Error::EmptyStack)));
}

/// A second push of a plane is refused and the sweep goes on.
#[test]
fn a_second_push_is_refused_and_the_sweep_goes_on() {
    let case = (0..40)
        .map(|i| random_case(&spec(40), i).unwrap())
        .find(|c| c.name.contains("-partial-") && c.stage == Stage::Stack && c.config.planes > 1)
        .unwrap();
    let last = *case.order.last().unwrap();
    assert!(case.order[..case.order.len() - 1].contains(&last));
    assert_eq!(
        cpu_result(&case).planes_pushed as usize,
        case.order.len() - 1
    );
}

/// The JUnit XML escapes names and messages and counts every case.
#[test]
fn junit_escapes_and_counts() {
    let case = |name: &str, status| CaseReport {
        name: name.into(),
        stage: "stack".into(),
        status,
        time_s: 0.5,
        bands: None,
        mismatches: Vec::new(),
        error: (status == Status::Error).then(|| "a <GPU> & \"error\"".to_string()),
        images: Vec::new(),
    };
    let a = AdapterReport {
        adapter: "llvmpipe <x>".into(),
        backend: "Vulkan".into(),
        device_type: "Cpu".into(),
        driver: String::new(),
        cases: vec![case("ok", Status::Pass), case("bad&", Status::Error)],
    };
    let r = Report::new(vec![a], Some(1), false);
    assert_eq!((r.passed, r.failed, r.status), (1, 1, Status::Fail));
    let x = r.junit();
    assert!(x.contains("name=\"bad&amp;\""), "{x}");
    assert!(
        x.contains("<error message=\"a &lt;GPU&gt; &amp; &quot;error&quot;\">"),
        "{x}"
    );
    assert!(x.contains("tests=\"2\" failures=\"1\""), "{x}");
    let s = Report::skipped("no GPU adapter found");
    assert_eq!(s.status, Status::Skipped);
    assert!(s
        .junit()
        .contains("<skipped message=\"no GPU adapter found\"/>"));
}

/// docs/design.md states the tolerances these constants hold.
#[test]
fn design_doc_states_the_tolerances() {
    let doc = include_str!("../../docs/design.md").replace("\n  ", " ");
    for (name, value) in [
        ("DEPTH_PLANES", tolerance::DEPTH_PLANES),
        ("CONFIDENCE", tolerance::CONFIDENCE),
        (
            "ILL_CONDITIONED_DEPTH_PLANES",
            tolerance::ILL_CONDITIONED_DEPTH_PLANES,
        ),
        (
            "ILL_CONDITIONED_EPSILONS",
            tolerance::ILL_CONDITIONED_EPSILONS,
        ),
    ] {
        let stated = format!("`{name}` = ");
        let at = doc
            .find(&stated)
            .unwrap_or_else(|| panic!("{stated} not in docs/design.md"));
        let text: String = doc[at + stated.len()..]
            .chars()
            .take_while(|c| c.is_ascii_digit() || *c == '.' || *c == 'e' || *c == '-')
            .collect();
        let text = text.trim_end_matches('.');
        assert_eq!(text.parse::<f32>().ok(), Some(value), "{name}: {text}");
    }
}
