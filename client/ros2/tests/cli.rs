//! The `canopy-ros2` binary's command line: bad arguments, parameters and environment are
//! clear errors that name what is wrong, before any DDS entity is made. (This target also
//! makes `cargo test --workspace` build the binary for the end-to-end tests in `tests/`.)

use std::process::{Command, Output};

fn node(args: &[&str], env: &[(&str, &str)]) -> Output {
    let mut command = Command::new(env!("CARGO_BIN_EXE_canopy-ros2"));
    command.args(args).env("NO_COLOR", "1");
    for (k, v) in env {
        command.env(k, v);
    }
    command.output().expect("run canopy-ros2")
}

fn fails_saying(out: &Output, says: &str) {
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "it should fail: {stderr}");
    assert!(
        stderr.contains(says),
        "the error should say {says:?}: {stderr}"
    );
}

#[test]
fn bad_ros_arguments_parameters_and_domains_are_named() {
    fails_saying(&node(&["--ros-args", "--frobnicate"], &[]), "--frobnicate");
    fails_saying(
        &node(&["--ros-args", "-p", "resolution"], &[]),
        "NAME:=VALUE",
    );
    fails_saying(
        &node(&["--ros-args", "-p", "resolution:=-0.1"], &[]),
        "parameter resolution: -0.1 is not positive",
    );
    fails_saying(
        &node(
            &[
                "--ros-args",
                "-p",
                "occupancy_min_z:=3",
                "-p",
                "occupancy_max_z:=1",
            ],
            &[],
        ),
        "inverted",
    );
    fails_saying(
        &node(
            &["--ros-args", "--params-file", "/nonexistent/params.yaml"],
            &[],
        ),
        "/nonexistent/params.yaml",
    );
    fails_saying(
        &node(&["--ros-args", "-r", "__ns:=robot1"], &[]),
        "a namespace starts with /",
    );
    fails_saying(
        &node(&[], &[("ROS_DOMAIN_ID", "999")]),
        "ROS_DOMAIN_ID \"999\"",
    );
    fails_saying(&node(&["--server", "http://127.0.0.1:1"], &[]), "--server");
}
