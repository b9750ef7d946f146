//! The tensor schema of a configuration equals the official state dict key for key (names,
//! shapes and order), for both shared golden cases.

use speal_core::model::schema;
use speal_host_tests::{golden_config, shared_dir};

fn official_keys(case: &str) -> Vec<(String, Vec<u32>)> {
    let path = shared_dir()
        .join("golden")
        .join(case)
        .join("state_dict_keys.txt");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    text.lines()
        .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
        .map(|l| {
            let mut f = l.split('\t');
            let name = f.next().unwrap().to_owned();
            let shape = f.next().unwrap().trim_matches(|c| c == '(' || c == ')');
            let dims = shape
                .split(',')
                .filter(|d| !d.trim().is_empty())
                .map(|d| d.trim().parse().unwrap())
                .collect();
            (name, dims)
        })
        .collect()
}

fn check(case: &str) {
    let config = golden_config(case);
    let mut ours = Vec::new();
    schema::for_each_tensor(&config, |k, s| {
        ours.push((k.to_string(), s.dims().to_vec()))
    })
    .unwrap();
    let theirs = official_keys(case);
    assert_eq!(ours.len(), theirs.len(), "{case}: tensor count");
    for (a, b) in ours.iter().zip(&theirs) {
        assert_eq!(a, b, "{case}");
    }
}

#[test]
fn kitti_small_schema_matches_the_official_state_dict() {
    check("geotransformer_kitti_small");
}

#[test]
fn threedmatch_small_schema_matches_the_official_state_dict() {
    check("geotransformer_3dmatch_small");
}

#[test]
fn full_presets_have_the_official_counts() {
    // facts §7.2: entries and scalars (parameters + buffers).
    let kitti = schema::counts(&speal_core::ModelConfig::geotransformer_kitti()).unwrap();
    assert_eq!(kitti, (316, 25_499_137 + 694));
    let m3d = schema::counts(&speal_core::ModelConfig::geotransformer_3dmatch()).unwrap();
    assert_eq!(m3d, (269, 9_829_377 + 623));
}
