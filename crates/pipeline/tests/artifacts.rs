//! The artifacts backend reads only what lies under its folders: files a mesh or a COCO
//! record names resolve under their own folder, and only regular files are opened.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::path::Path;

use la3d_geometry::mesh::mesh_to_glb;
use la3d_pipeline::artifacts::{file_under, read_file, read_mesh};
use la3d_testkit::cuboid::coloured_cuboid;
use la3d_testkit::temp_dir;

/// The cuboid as a `.gltf` whose one buffer is the external file `buffer_uri`, and that
/// buffer's bytes.
fn gltf_with_external_buffer(buffer_uri: &str) -> (Vec<u8>, Vec<u8>) {
    let glb = mesh_to_glb(&coloured_cuboid());
    let word = |at: usize| u32::from_le_bytes(glb[at..at + 4].try_into().unwrap()) as usize;
    let json_len = word(12);
    let mut json: serde_json::Value = serde_json::from_slice(&glb[20..20 + json_len]).unwrap();
    let bin_at = 20 + json_len;
    let bin = glb[bin_at + 8..bin_at + 8 + word(bin_at)].to_vec();
    json["buffers"][0]["uri"] = serde_json::Value::String(buffer_uri.to_string());
    (serde_json::to_vec(&json).unwrap(), bin)
}

fn write_object(dir: &Path, buffer_uri: &str, buffer_at: &Path) {
    let objects = dir.join("objects");
    std::fs::create_dir_all(&objects).unwrap();
    let (gltf, bin) = gltf_with_external_buffer(buffer_uri);
    std::fs::write(objects.join("1.gltf"), gltf).unwrap();
    std::fs::write(buffer_at, bin).unwrap();
}

#[test]
fn a_gltf_reads_its_buffer_beside_it() {
    let dir = temp_dir("gltf-beside");
    write_object(&dir, "1.bin", &dir.join("objects/1.bin"));
    let mesh = read_mesh(&dir, 1).unwrap();
    assert_eq!(mesh.positions.len(), coloured_cuboid().positions.len());
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_gltf_cannot_make_the_worker_read_files_outside_its_folder() {
    let dir = temp_dir("gltf-escape");
    let outside = temp_dir("gltf-outside");
    let secret = outside.join("secret.bin");
    let absolute = secret.display().to_string();
    for uri in [
        absolute.as_str(),
        "../../secret.bin",
        "file:///etc/passwd",
        "/etc/passwd",
    ] {
        write_object(&dir, uri, &secret);
        let err = read_mesh(&dir, 1).unwrap_err().to_string();
        assert!(
            err.contains("1.gltf") && err.contains("only a file name under"),
            "{uri}: {err}"
        );
    }
    // A link beside the mesh that points outside is refused too.
    write_object(&dir, "link.bin", &secret);
    std::os::unix::fs::symlink(&secret, dir.join("objects/link.bin")).unwrap();
    let err = read_mesh(&dir, 1).unwrap_err().to_string();
    assert!(err.contains("outside"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
    std::fs::remove_dir_all(&outside).ok();
}

#[test]
fn names_from_input_stay_under_their_folder_and_only_regular_files_are_read() {
    let dir = temp_dir("file-under");
    std::fs::create_dir_all(dir.join("sub")).unwrap();
    std::fs::write(dir.join("sub/a.jpg"), b"x").unwrap();
    assert_eq!(
        file_under(&dir, "sub/a.jpg").unwrap(),
        dir.join("sub/a.jpg").canonicalize().unwrap()
    );
    assert!(file_under(&dir, "./sub/a.jpg").is_ok());
    for bad in ["", "/etc/hostname", "sub/../../x.jpg", "http://host/a.jpg"] {
        assert!(file_under(&dir, bad).is_err(), "{bad:?} accepted");
    }
    // A FIFO would block the reader forever: it is refused before it is opened.
    let fifo = dir.join("fifo.npy");
    let made = std::process::Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .unwrap();
    assert!(made.success());
    let err = read_file(&fifo).unwrap_err().to_string();
    assert!(err.contains("not a regular file"), "{err}");
    let err = read_file(&dir).unwrap_err().to_string();
    assert!(err.contains("not a regular file"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

/// The side JSON files: a camera whose size does not fit 32 bits was truncated to a small
/// one; an elevation of 1e9 degrees or of text was taken, or ignored. Each is an error that
/// names the file and the field.
#[test]
fn side_files_with_impossible_values_are_named() {
    use la3d_pipeline::artifacts::{parse_camera, parse_elevation};
    let k = "[[500, 0, 320], [0, 500, 240], [0, 0, 1]]";
    let good = format!("{{\"K\": {k}, \"W\": 640, \"H\": 480}}");
    let camera = parse_camera("cam_params.json", good.as_bytes()).unwrap();
    assert_eq!((camera.width, camera.height), (640, 480));
    for (text, field) in [
        (
            format!("{{\"K\": {k}, \"W\": 4294967936, \"H\": 480}}"),
            "`W`",
        ),
        (format!("{{\"K\": {k}, \"W\": 640}}"), "`H`"),
        (format!("{{\"K\": {k}, \"W\": -640, \"H\": 480}}"), "`W`"),
        (
            "{\"K\": [[1, 2]], \"W\": 640, \"H\": 480}".to_string(),
            "`K`",
        ),
    ] {
        let e = parse_camera("cam_params.json", text.as_bytes())
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("cam_params.json") && e.contains(field),
            "{text}: {e}"
        );
    }
    assert_eq!(
        parse_elevation("1.elevation.json", b"{\"elevation_deg\": 12.5}").unwrap(),
        12.5
    );
    for text in [
        "{\"elevation_deg\": 1e9}",
        "{\"elevation_deg\": \"high\"}",
        "{\"elevation\": 12}",
        "[12]",
        "{\"elevation_deg\": -91}",
    ] {
        let e = parse_elevation("1.elevation.json", text.as_bytes())
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("1.elevation.json")
                && (e.contains("elevation_deg") || e.contains("expected")),
            "{text}: {e}"
        );
    }
}
