//! `allphotons check-config` through the binary: every problem printed, exit codes, JSON.

use std::process::{Command, Output};

fn allphotons(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_allphotons"))
        .args(args)
        .output()
        .expect("binary runs")
}

const BAD: &str = r#"
[devices.spad]
driver = "pf32"
usb = "1:4"
[devices.laser]
driver = "superk"
port = "/dev/ttyUSB0"
[devices.stage]
driver = "apt"
port = "/dev/ttyUSB0"
[stage]
x_limits = [0.0, 50.0]
z_limits = [0.0, 50.0]
[laser]
max_power_percent = 0.0
[api]
listen = "0.0.0.0:7878"
"#;

#[test]
fn a_bad_rig_prints_every_problem_and_fails() {
    let tmp = tempfile::tempdir().unwrap();
    let rig = tmp.path().join("rig.toml");
    std::fs::write(&rig, BAD).unwrap();
    let path = rig.to_str().unwrap();
    let o = allphotons(&["check-config", path]);
    assert!(!o.status.success());
    let stdout = String::from_utf8_lossy(&o.stdout);
    let lines: Vec<&str> = stdout.lines().collect();
    assert_eq!(
        lines,
        [
            format!(
                "error: {path}: devices.stage.port: serial port /dev/ttyUSB0 is already used by \
                 devices.laser; each device needs its own"
            ),
            format!("error: {path}: laser.max_power_percent: must be in (0, 100] %, got 0"),
            format!(
                "error: {path}: api.token: missing; api.listen = \"0.0.0.0:7878\" is not a \
                 loopback address, so a bearer token is required (or listen on 127.0.0.1)"
            ),
        ]
    );
    assert_eq!(
        String::from_utf8_lossy(&o.stderr).trim_end(),
        format!("error: {path}: 3 problem(s); fix them and run check-config again")
    );

    let o = allphotons(&["check-config", path, "--json"]);
    assert!(!o.status.success());
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["ok"], false);
    let keys: Vec<&str> = v["errors"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["key"].as_str().unwrap())
        .collect();
    assert_eq!(
        keys,
        ["devices.stage.port", "laser.max_power_percent", "api.token"]
    );
    assert_eq!(v["errors"][0]["kind"], "Conflict");
}

#[test]
fn the_sim_rig_and_a_good_file_pass() {
    let o = allphotons(&["check-config", "--sim", "--json"]);
    assert!(o.status.success());
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["ok"], true);
    assert_eq!(v["devices"].as_array().unwrap().len(), 4);
    assert_eq!(v["devices"][0]["connection"], "simulated");

    let tmp = tempfile::tempdir().unwrap();
    let rig = tmp.path().join("rig.toml");
    std::fs::write(
        &rig,
        "[devices.spad]\ndriver = \"sim\"\n[devices.laser]\ndriver = \"sim\"\n\
         [api]\nlisten = \"10.1.2.3:80\"\ntoken = \"short\"\n",
    )
    .unwrap();
    let path = rig.to_str().unwrap();
    // A weak token on a network address is an error (serve refuses to start with it), named
    // with the key and the rule; it was only a warning before issue 13.
    let o = allphotons(&["check-config", path]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stdout).into_owned() + &String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains(&format!(
            "{path}: api.token: the token has 5 characters; a token for a non-loopback address \
             needs at least 16 random characters"
        )),
        "{err}"
    );
    let o = allphotons(&["check-config", &format!("{path}.missing")]);
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).starts_with(&format!(
            "error: cannot read the rig file {path}.missing; check the path"
        )),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
}
