//! Who may call what: the write and read tokens (weak ones refused before anything is
//! written), and TLS.

use super::*;

#[test]
fn a_short_or_placeholder_token_is_refused_before_the_learner_writes_anything() {
    let d = root("weak-token");
    for (token, says) in [
        ("s3cret", "fewer than 16"),
        ("change-me", "placeholder"),
        ("please-change-me-now", "placeholder"),
    ] {
        let o = common::learner_command(&d, "127.0.0.1:0", false, &["--token", token])
            .stderr(Stdio::piped())
            .output()
            .unwrap();
        assert!(!o.status.success(), "{token}");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            err.contains("the token is refused") && err.contains(says),
            "{token}: {err}"
        );
        assert!(!d.join("run").exists(), "{token}: nothing written");
    }
}

#[test]
fn without_the_token_the_learner_answers_unauthenticated() {
    let dir = root("token");
    let learner = Learner::start(&dir, false, &["--token", "t0ken-t0ken-t0ken-t0ken"]);
    rt().block_on(async {
        let mut c = client(&learner.addr).await;
        let err = c.status(pb::StatusRequest {}).await.unwrap_err();
        assert_eq!(err.code(), Code::Unauthenticated);
        let (acks, err) = push(&mut c, vec![batch("a", 0, 5)]).await;
        assert!(acks.is_empty());
        assert_eq!(err.unwrap().code(), Code::Unauthenticated);
        let channel = Channel::from_shared(format!("http://{}", learner.addr))
            .unwrap()
            .connect()
            .await
            .unwrap();
        let token: tonic::metadata::MetadataValue<_> =
            "Bearer t0ken-t0ken-t0ken-t0ken".parse().unwrap();
        let mut ok = LearnerClient::with_interceptor(channel, move |mut r: tonic::Request<()>| {
            r.metadata_mut().insert("authorization", token.clone());
            Ok(r)
        });
        ok.status(pb::StatusRequest {}).await.unwrap();
    });
}

const WRITE: &str = "wr1te-t0ken-wr1te-t0ken";
const READ: &str = "r3ad-t0ken-r3ad-t0ken";

#[test]
fn a_read_token_gets_status_describe_and_plan_but_cannot_push_or_subscribe_and_the_write_token_can()
{
    let dir = root("read-token");
    let mut child = common::learner_command(&dir, "127.0.0.1:0", false, &["--token", WRITE])
        .env("HEXGAIT_READ_TOKEN", READ)
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let addr = common::listening_address(&mut child);
    let mut learner = Learner { child, addr };
    rt().block_on(async {
        let mut reader = client_with(&learner.addr, READ).await;
        let s = reader
            .status(pb::StatusRequest {})
            .await
            .unwrap()
            .into_inner();
        assert_eq!(s.transitions_received, 0);
        reader.describe(pb::DescribeRequest {}).await.unwrap();
        // Plan passes the check: an empty request gets the planner's own answer.
        let channel = Channel::from_shared(format!("http://{}", learner.addr))
            .unwrap()
            .connect()
            .await
            .unwrap();
        let auth = hexgait_proto::client::TokenHeader::new(Some(READ)).unwrap();
        let mut planner = pb::planner_client::PlannerClient::with_interceptor(channel, auth);
        let e = planner.plan(pb::PlanRequest::default()).await.unwrap_err();
        assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
        // Pushing and the weights need the write token.
        let (acks, err) = push(&mut reader, vec![batch("r", 0, 5)]).await;
        assert!(acks.is_empty());
        let err = err.expect("the read token pushed");
        assert_eq!(err.code(), Code::PermissionDenied, "{err:?}");
        assert!(err.message().contains("write token"), "{}", err.message());
        let e = reader
            .subscribe_weights(pb::SubscribeWeightsRequest {
                actor_id: "r".into(),
                have_version: 0,
            })
            .await
            .unwrap_err();
        assert_eq!(e.code(), Code::PermissionDenied, "{e:?}");
        // A wrong token is not a read token.
        let mut stranger = client_with(&learner.addr, "n0t-the-t0ken-n0t-the-t0ken").await;
        let e = stranger.status(pb::StatusRequest {}).await.unwrap_err();
        assert_eq!(e.code(), Code::Unauthenticated, "{e:?}");
        // The write token pushes, and reads.
        let mut writer = client_with(&learner.addr, WRITE).await;
        let (acks, err) = push(&mut writer, vec![batch("w", 0, 5)]).await;
        assert!(
            err.is_none() && acks.len() == 1 && acks[0].accepted == 5,
            "{err:?}"
        );
        writer.status(pb::StatusRequest {}).await.unwrap();
        let s = reader
            .status(pb::StatusRequest {})
            .await
            .unwrap()
            .into_inner();
        assert_eq!(
            s.transitions_received, 5,
            "only the writer's batch was taken"
        );
    });
    assert!(learner.alive());
}

#[test]
fn a_read_token_alone_or_equal_to_the_token_or_weak_is_refused_before_the_learner_writes_anything()
{
    let d = root("read-token-bad");
    for (token, read, says) in [
        (None, READ, "needs a token"),
        (Some(WRITE), WRITE, "differ"),
        (Some(WRITE), "short", "the read token is refused"),
    ] {
        let mut cmd = common::learner_command(&d, "127.0.0.1:0", false, &[]);
        if let Some(t) = token {
            cmd.args(["--token", t]);
        }
        let o = cmd
            .env("HEXGAIT_READ_TOKEN", read)
            .stderr(Stdio::piped())
            .output()
            .unwrap();
        assert!(!o.status.success(), "{token:?} {read}");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(says), "{token:?} {read}: {err}");
        assert!(
            !err.contains(READ) && !err.contains(WRITE),
            "a token is printed: {err}"
        );
        assert!(!d.join("run").exists(), "{read}: nothing written");
    }
}

/// A self-signed certificate for 127.0.0.1 and `localhost`, written as `NAME-cert.pem` and
/// `NAME-key.pem` in `dir`: their paths.
fn self_signed(dir: &Path, name: &str) -> (std::path::PathBuf, std::path::PathBuf) {
    let c =
        rcgen::generate_simple_self_signed(vec!["127.0.0.1".into(), "localhost".into()]).unwrap();
    let (cert, key) = (
        dir.join(format!("{name}-cert.pem")),
        dir.join(format!("{name}-key.pem")),
    );
    std::fs::write(&cert, c.cert.pem()).unwrap();
    std::fs::write(&key, c.key_pair.serialize_pem()).unwrap();
    (cert, key)
}

/// `hexgait ARGS` with `HEXGAIT_TOKEN=token` and no read token: its output.
fn hexgait_with_token(token: &str, args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_hexgait"))
        .args(args)
        .env("HEXGAIT_TOKEN", token)
        .env_remove("HEXGAIT_READ_TOKEN")
        .output()
        .unwrap()
}

#[test]
fn over_tls_a_learner_answers_a_client_trusting_its_certificate_and_no_plain_text_client() {
    let dir = root("tls");
    let (cert, key) = self_signed(&dir, "learner");
    let (other, _) = self_signed(&dir, "other");
    let (cert_s, key_s) = (cert.to_str().unwrap(), key.to_str().unwrap());
    let mut child = common::learner_command(
        &dir,
        "127.0.0.1:0",
        false,
        &["--token", WRITE, "--tls-cert", cert_s, "--tls-key", key_s],
    )
    .stderr(Stdio::inherit())
    .spawn()
    .unwrap();
    let addr = common::listening_address(&mut child);
    let mut learner = Learner { child, addr };
    let a = learner.addr.clone();
    let text = |o: &std::process::Output| {
        String::from_utf8_lossy(&o.stdout).into_owned() + &String::from_utf8_lossy(&o.stderr)
    };
    // Trusting the certificate (the server's name is the address's host, 127.0.0.1): Status.
    let ok = hexgait_with_token(
        WRITE,
        &["status", "--server", &a, "--tls-ca", cert_s, "--json"],
    );
    assert!(ok.status.success(), "{}", text(&ok));
    let s: serde_json::Value = serde_json::from_slice(&ok.stdout).unwrap();
    assert_eq!(s["method"], "hybrid-masac", "{s}");
    let https = format!("https://{a}");
    let ok = hexgait_with_token(WRITE, &["status", "--server", &https, "--tls-ca", cert_s]);
    assert!(ok.status.success(), "{}", text(&ok));
    let port = a.rsplit(':').next().unwrap();
    let by_name = hexgait_with_token(
        WRITE,
        &[
            "status",
            "--server",
            &format!("localhost:{port}"),
            "--tls-ca",
            cert_s,
        ],
    );
    assert!(by_name.status.success(), "{}", text(&by_name));
    // Health over TLS too (the probes' command).
    let health = hexgait_with_token(WRITE, &["health", "--server", &a, "--tls-ca", cert_s]);
    assert!(health.status.success(), "{}", text(&health));
    // A plain-text client gets nothing; nor does one trusting another certificate, or one
    // expecting another name.
    let plain = hexgait_with_token(WRITE, &["status", "--server", &a]);
    assert!(!plain.status.success(), "{}", text(&plain));
    let other = hexgait_with_token(
        WRITE,
        &[
            "status",
            "--server",
            &a,
            "--tls-ca",
            other.to_str().unwrap(),
        ],
    );
    assert!(!other.status.success(), "{}", text(&other));
    let name = hexgait_with_token(
        WRITE,
        &[
            "status",
            "--server",
            &a,
            "--tls-ca",
            cert_s,
            "--tls-domain",
            "example.invalid",
        ],
    );
    assert!(!name.status.success(), "{}", text(&name));
    // TLS does not replace the token.
    let no_token = hexgait_with_token(
        "n0t-the-t0ken-n0t-the-t0ken",
        &["status", "--server", &a, "--tls-ca", cert_s],
    );
    assert!(
        text(&no_token).contains("Unauthenticated"),
        "{}",
        text(&no_token)
    );
    // Bad client settings are clear errors, not tries.
    let no_ca = hexgait_with_token(WRITE, &["status", "--server", &https]);
    assert!(text(&no_ca).contains("--tls-ca"), "{}", text(&no_ca));
    let http = format!("http://{a}");
    let mixed = hexgait_with_token(WRITE, &["status", "--server", &http, "--tls-ca", cert_s]);
    assert!(text(&mixed).contains("http://"), "{}", text(&mixed));
    for o in [&plain, &other, &name, &no_ca, &mixed] {
        assert!(!text(o).contains("panicked"), "{}", text(o));
    }
    assert!(learner.alive());
}

#[test]
fn a_missing_or_unusable_tls_file_is_a_clear_error_before_the_learner_writes_anything() {
    let d = root("tls-bad");
    let (cert, key) = self_signed(&d, "good");
    let (other_cert, _) = self_signed(&d, "other");
    let garbage = d.join("garbage.pem");
    std::fs::write(&garbage, "not a certificate\n").unwrap();
    let missing = d.join("missing.pem");
    let p = |p: &Path| p.to_str().unwrap().to_string();
    for (c, k, says) in [
        (
            p(&missing),
            p(&key),
            format!("reading --tls-cert {}", p(&missing)),
        ),
        (
            p(&cert),
            p(&missing),
            format!("reading --tls-key {}", p(&missing)),
        ),
        (p(&garbage), p(&key), "unusable".to_string()),
        (p(&cert), p(&garbage), "unusable".to_string()),
        // A key that is not the certificate's.
        (p(&other_cert), p(&key), "unusable".to_string()),
    ] {
        let o = common::learner_command(&d, "127.0.0.1:0", false, &["--tls-cert", &c])
            .args(["--tls-key", &k])
            .stderr(Stdio::piped())
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{c} {k}: started");
        assert!(err.contains(&says), "{c} {k}: {err}");
        assert!(!err.contains("panicked"), "{err}");
        assert!(!d.join("run").exists(), "{c} {k}: nothing written");
    }
    let o = common::learner_command(&d, "127.0.0.1:0", false, &["--tls-cert", &p(&cert)])
        .stderr(Stdio::piped())
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&o.stderr).contains("both --tls-cert and --tls-key"));
    // A client's CA file that holds no certificate.
    let o = hexgait_with_token(
        WRITE,
        &[
            "status",
            "--server",
            "127.0.0.1:1",
            "--tls-ca",
            &p(&garbage),
        ],
    );
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("no PEM certificate"),
        "{err}"
    );
}
