//! The PyTorch reference that makes our fixtures must itself be right: its DINOv2 is checked
//! against transformers' own `Dinov2Model` on the same state_dict (strict load, same features).

mod common;

#[test]
fn reference_backbone_equals_transformers_dinov2() {
    let out = std::process::Command::new(common::python())
        .arg(common::root().join("tests/reference/check_reference_vs_hf.py"))
        .output()
        .unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    eprintln!("{text}");
    assert!(out.status.success(), "{text}");
    assert!(
        text.contains("full: reference vs transformers Dinov2Model"),
        "{text}"
    );
}
