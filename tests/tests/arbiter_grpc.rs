//! A remote client sends state/action pairs to an in-process arbiter over gRPC.

use tonic::Code;
use ts2c_core::{EnsembleConfig, RuleConfig};
use ts2c_proto::v1 as pb;
use ts2c_proto::v1::arbiter_client::ArbiterClient;
use ts2c_server::roles::arbiter::ArbiterConfig;
use ts2c_tests::{channel, start_arbiter};

const OBS: usize = 3;
const ACT: usize = 1;

fn config(warmup_steps: u64) -> ArbiterConfig {
    ArbiterConfig {
        run_id: "test".into(),
        obs_dim: OBS,
        act_dim: ACT,
        rule: RuleConfig::ts2c(),
        ensemble: EnsembleConfig {
            members: 4,
            hidden: vec![16],
            batch_size: 8,
            ..EnsembleConfig::default()
        },
        warmup_steps,
        max_batch: 64,
        replay_capacity: 1000,
        ..ArbiterConfig::default()
    }
}

fn item(i: usize) -> pb::DecideItem {
    let x = i as f32 * 0.1;
    pb::DecideItem {
        env_id: i as u32,
        step: 0,
        obs: vec![x.cos(), x.sin(), 0.5 - x],
        student_action: vec![(x - 0.3).clamp(-1.0, 1.0)],
        teacher_action: vec![0.25],
        ..Default::default()
    }
}

fn request(n: usize) -> pb::DecideRequest {
    pb::DecideRequest {
        run_id: "test".into(),
        worker_id: "w0".into(),
        items: (0..n).map(item).collect(),
        env_steps: false,
    }
}

/// `request(n)` for states of the run's own environments (they advance warmup).
fn env_request(n: usize) -> pb::DecideRequest {
    pb::DecideRequest {
        env_steps: true,
        ..request(n)
    }
}

#[tokio::test]
async fn remote_client_gets_decisions_for_a_batch() {
    let server = start_arbiter(config(0)).await;
    let mut client = ArbiterClient::new(channel(server.addr).await);
    let reply = client
        .decide(request(16))
        .await
        .expect("decide")
        .into_inner();
    assert!(!reply.warmup);
    assert_eq!(reply.decisions.len(), 16);
    for (i, d) in reply.decisions.iter().enumerate() {
        let want = if d.takeover {
            vec![0.25]
        } else {
            item(i).student_action
        };
        assert_eq!(d.action, want, "behaviour action follows the takeover flag");
        assert_eq!(d.teacher_action, vec![0.25]);
        assert!(
            ["student", "value_gap", "uncertainty"].contains(&d.reason.as_str()),
            "{}",
            d.reason
        );
        let gap_fires = d.mean_dq > 1.2;
        assert_eq!(
            d.takeover,
            gap_fires || d.q_student_var > 2.5,
            "TS2C rule on the reported statistics"
        );
    }
}

#[tokio::test]
async fn warmup_lets_the_teacher_drive_with_noise() {
    let server = start_arbiter(config(20)).await;
    let mut client = ArbiterClient::new(channel(server.addr).await);
    for _ in 0..3 {
        let outside = client.decide(request(16)).await.unwrap().into_inner();
        assert!(outside.warmup, "outside calls leave the schedule alone");
    }
    let reply = client.decide(env_request(16)).await.unwrap().into_inner();
    assert!(reply.warmup);
    assert!(
        reply
            .decisions
            .iter()
            .all(|d| d.takeover && d.reason == "warmup")
    );
    assert!(reply.decisions.iter().all(|d| d.action[0].abs() <= 1.0));
    assert!(
        reply.decisions.iter().any(|d| d.action[0] != 0.25),
        "noise is added"
    );
    // 16 + 16 > 20 env steps: the second call leaves warmup.
    let second = client.decide(env_request(16)).await.unwrap().into_inner();
    assert!(
        second.warmup,
        "decided while still in warmup at the call's start"
    );
    let third = client.decide(request(4)).await.unwrap().into_inner();
    assert!(!third.warmup);
}

#[tokio::test]
async fn decide_stream_answers_each_request_in_order() {
    let server = start_arbiter(config(0)).await;
    let mut client = ArbiterClient::new(channel(server.addr).await);
    let requests = tokio_stream::iter(vec![request(1), request(2), request(3)]);
    let mut replies = client.decide_stream(requests).await.unwrap().into_inner();
    let mut sizes = Vec::new();
    while let Some(r) = tokio_stream::StreamExt::next(&mut replies).await {
        sizes.push(r.unwrap().decisions.len());
    }
    assert_eq!(sizes, [1, 2, 3]);
}

#[tokio::test]
async fn bad_input_gets_a_clear_status_and_the_service_goes_on() {
    let server = start_arbiter(config(0)).await;
    let mut client = ArbiterClient::new(channel(server.addr).await);
    let cases: Vec<(pb::DecideRequest, Code, &str)> = vec![
        (
            {
                let mut r = request(2);
                r.items[1].obs.pop();
                r
            },
            Code::InvalidArgument,
            "obs has 2 values, expected 3",
        ),
        (
            {
                let mut r = request(2);
                r.items[0].student_action[0] = f32::NAN;
                r
            },
            Code::InvalidArgument,
            "must be finite",
        ),
        (
            {
                let mut r = request(1);
                r.items[0].obs[0] = f32::INFINITY;
                r
            },
            Code::InvalidArgument,
            "must be finite",
        ),
        (
            {
                let mut r = request(1);
                r.items[0].student_action[0] = 3.0;
                r
            },
            Code::InvalidArgument,
            "outside [-1, 1]",
        ),
        (
            {
                let mut r = request(2);
                r.items[1].teacher_action.clear();
                r
            },
            Code::InvalidArgument,
            "teacher_action has 0 values",
        ),
        (request(0), Code::InvalidArgument, "empty batch"),
        (
            request(65),
            Code::ResourceExhausted,
            "exceeds the limit of 64",
        ),
        (
            {
                let mut r = request(1);
                r.items[0].obs = vec![0.0; 2 << 20];
                r
            },
            Code::ResourceExhausted,
            "bytes exceeds the limit",
        ),
        (
            {
                let mut r = request(1);
                r.run_id = "other".into();
                r
            },
            Code::NotFound,
            "run \"other\"",
        ),
    ];
    for (req, code, text) in cases {
        let status = client.decide(req).await.expect_err("refused");
        assert_eq!(status.code(), code, "{status:?}");
        assert!(
            status.message().contains(text),
            "{:?} should say {text:?}",
            status.message()
        );
    }
    assert_eq!(
        server.handle.refusals().total(),
        9,
        "every refusal is counted"
    );
    let ok = client
        .decide(request(4))
        .await
        .expect("still serving")
        .into_inner();
    assert_eq!(ok.decisions.len(), 4);
}

#[tokio::test]
async fn health_and_reflection_are_served() {
    let server = start_arbiter(config(0)).await;
    let ch = channel(server.addr).await;
    let mut health = tonic_health::pb::health_client::HealthClient::new(ch.clone());
    let status = health
        .check(tonic_health::pb::HealthCheckRequest {
            service: "ts2c.v1.Arbiter".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        status.status,
        tonic_health::pb::health_check_response::ServingStatus::Serving as i32
    );

    use tonic_reflection::pb::v1::ServerReflectionRequest;
    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
    let mut reflection = ServerReflectionClient::new(ch);
    let req = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut replies = reflection
        .server_reflection_info(tokio_stream::iter(vec![req]))
        .await
        .unwrap()
        .into_inner();
    let reply = tokio_stream::StreamExt::next(&mut replies)
        .await
        .unwrap()
        .unwrap();
    let Some(MessageResponse::ListServicesResponse(list)) = reply.message_response else {
        panic!("no service list")
    };
    let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
    assert!(names.contains(&"ts2c.v1.Arbiter".to_string()), "{names:?}");
    assert!(
        names.contains(&"grpc.health.v1.Health".to_string()),
        "{names:?}"
    );
}

/// Sends its bytes as they are: a client that does not speak protobuf.
#[derive(Clone, Default)]
struct RawCodec;

struct RawEncoder;

impl tonic::codec::Encoder for RawEncoder {
    type Item = Vec<u8>;
    type Error = tonic::Status;

    fn encode(
        &mut self,
        item: Vec<u8>,
        dst: &mut tonic::codec::EncodeBuf<'_>,
    ) -> Result<(), tonic::Status> {
        bytes::BufMut::put_slice(dst, &item);
        Ok(())
    }
}

impl tonic::codec::Codec for RawCodec {
    type Encode = Vec<u8>;
    type Decode = pb::DecideResponse;
    type Encoder = RawEncoder;
    type Decoder = tonic_prost::ProstDecoder<pb::DecideResponse>;

    fn encoder(&mut self) -> RawEncoder {
        RawEncoder
    }

    fn decoder(&mut self) -> Self::Decoder {
        tonic_prost::ProstDecoder::default()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_body_that_is_not_protobuf_is_an_invalid_argument_and_counted() {
    let server = start_arbiter(config(0)).await;
    let ch = channel(server.addr).await;
    let before = ts2c_proto::codec::undecodable_messages();
    let mut raw = tonic::client::Grpc::new(ch.clone());
    raw.ready().await.unwrap();
    let path = tonic::codegen::http::uri::PathAndQuery::from_static("/ts2c.v1.Arbiter/Decide");
    // 0xff starts a field with wire type 7, which protobuf does not have.
    let status = raw
        .unary(tonic::Request::new(vec![0xff; 16]), path, RawCodec)
        .await
        .expect_err("not protobuf");
    assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
    assert!(
        status.message().contains("not a DecideRequest"),
        "{status:?}"
    );
    let stats = ArbiterClient::new(ch)
        .stats(pb::StatsRequest {
            run_id: "test".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert!(stats.undecodable > before, "counted: {stats:?}");
}
