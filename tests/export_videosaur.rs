//! export/export_videosaur.py: every accepted checkpoint form, and clear refusals.

mod common;

use std::path::Path;
use std::process::Command;

use common::*;

fn py(script: &str) {
    let out = Command::new(python())
        .arg("-c")
        .arg(script)
        .current_dir(root())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "python failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

fn export(ckpt: &Path, out: &Path, extra: &[&str]) -> (i32, String, String) {
    let tiny = [
        "--image-size",
        "32",
        "--num-slots",
        "3",
        "--backbone-heads",
        "2",
        "--predictor-heads",
        "2",
        "--decoder-heads",
        "2",
    ];
    let paths = [ckpt.as_os_str(), out.as_os_str()];
    let flags = tiny.iter().chain(extra).map(std::ffi::OsStr::new);
    let o = run_script("export/export_videosaur.py", paths.into_iter().chain(flags));
    (
        o.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

#[test]
fn lightning_and_bare_state_dicts_export_to_the_same_tensors() {
    let dir = tempfile::tempdir().unwrap();
    let tiny = fixture_dir("tiny", "encoder");
    let bare = dir.path().join("bare.pt");
    py(&format!(
        "import torch; sd = torch.load('{}', weights_only=False)['state_dict']; torch.save(sd, '{}')",
        tiny.join("videosaur_hf.ckpt").display(),
        bare.display()
    ));
    let reference = load(&tiny.join("encoder_hf.safetensors"));
    for src in [tiny.join("videosaur_hf.ckpt"), bare] {
        let out = dir.path().join("enc.safetensors");
        let (code, stdout, err) = export(&src, &out, &[]);
        assert_eq!(code, 0, "{err}");
        assert!(stdout.contains("backbone hf"), "{stdout}");
        let got = load(&out);
        assert_eq!(got.len(), reference.len());
        for (k, v) in &reference {
            assert_eq!(max_abs_diff(&got[k], v), 0.0, "{k}");
        }
    }
}

#[test]
fn timm_layout_gets_antialiased_table_and_no_final_norm() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("enc.safetensors");
    let (code, stdout, err) = export(
        &fixture_dir("tiny", "encoder").join("videosaur_timm.pt"),
        &out,
        &[],
    );
    assert_eq!(code, 0, "{err}");
    assert!(
        stdout.contains("backbone timm")
            && stdout.contains("final LN off")
            && stdout.contains("bicubic_antialias"),
        "{stdout}"
    );
    let got = load(&out);
    assert!(!got.contains_key("encoder.module.backbone.layernorm.weight"));
    assert!(
        got.contains_key("encoder.module.backbone.encoder.layer.1.attention.attention.value.bias")
    );
}

#[test]
fn no_decoder_option_drops_the_decoder() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("enc.safetensors");
    let (code, _, err) = export(
        &fixture_dir("tiny", "encoder").join("videosaur_hf.ckpt"),
        &out,
        &["--no-decoder"],
    );
    assert_eq!(code, 0, "{err}");
    assert!(load(&out).keys().all(|k| !k.starts_with("decoder.")));
}

#[test]
fn unknown_layout_is_refused_with_its_keys() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = dir.path().join("resnet.pt");
    py(&format!(
        "import torch; torch.save({{'conv1.weight': torch.zeros(4, 3, 3, 3), 'fc.bias': torch.zeros(4)}}, '{}')",
        ckpt.display()
    ));
    let out = dir.path().join("enc.safetensors");
    let (code, _, err) = export(&ckpt, &out, &[]);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("resnet.pt") && err.contains("not a VideoSAUR checkpoint"),
        "{err}"
    );
    assert!(
        err.contains("unexpected") && err.contains("conv1.weight") && err.contains("fc.bias"),
        "{err}"
    );
    assert!(!out.exists());
}

#[test]
fn missing_and_unexpected_keys_are_listed() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = dir.path().join("broken.ckpt");
    py(&format!(
        "import torch; c = torch.load('{}', weights_only=False); sd = c['state_dict']; \
         del sd['processor.module.corrector.to_v.weight']; sd['processor.module.corrector.mlp.0.weight'] = torch.zeros(2); \
         torch.save(c, '{}')",
        fixture_dir("tiny", "encoder").join("videosaur_hf.ckpt").display(),
        ckpt.display()
    ));
    let (code, _, err) = export(&ckpt, &dir.path().join("enc.safetensors"), &[]);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("broken.ckpt")
            && err.contains("1 missing key(s)")
            && err.contains("processor.module.corrector.to_v.weight"),
        "{err}"
    );
    assert!(
        err.contains("1 unexpected key(s)")
            && err.contains("processor.module.corrector.mlp.0.weight"),
        "{err}"
    );
}

#[test]
fn truncated_and_missing_checkpoints_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let bytes = std::fs::read(fixture_dir("tiny", "encoder").join("videosaur_hf.ckpt")).unwrap();
    let ckpt = dir.path().join("cut.ckpt");
    std::fs::write(&ckpt, &bytes[..bytes.len() / 3]).unwrap();
    let (code, _, err) = export(&ckpt, &dir.path().join("enc.safetensors"), &[]);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("cut.ckpt") && err.contains("cannot be read as a PyTorch checkpoint"),
        "{err}"
    );
    let (code, _, err) = export(
        &dir.path().join("absent.ckpt"),
        &dir.path().join("enc.safetensors"),
        &[],
    );
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("absent.ckpt") && err.contains("no such file"),
        "{err}"
    );
}

#[test]
fn wrong_image_size_for_the_decoder_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    // argparse keeps the last value, so this overrides the helper's --image-size 32
    let (code, _, err) = export(
        &fixture_dir("tiny", "encoder").join("videosaur_hf.ckpt"),
        &dir.path().join("enc.safetensors"),
        &["--image-size", "40"],
    );
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("pos_emb has 64 positions") && err.contains("100 patches"),
        "{err}"
    );
}
