use speal_host_tests::golden::{Golden, GoldenPyramid};
#[test]
fn loads() {
    let g = Golden::case("geotransformer_kitti_small");
    let inputs = g.npz("inputs");
    let p = GoldenPyramid::load(&inputs, 5);
    assert_eq!(p.points[4].len(), 223);
    let v = p.view();
    assert_eq!(v.neighbors[0].rows(), 14266);
    let b = g.npz("backbone_blocks");
    assert_eq!(b.get("encoder1_1").shape, vec![64, 16]);
}
