//! The gRPC API (`proto/vla/v1/policy.proto`) and LeRobot's async-inference service
//! (`proto/lerobot/transport.proto`), with the standard health service and server
//! reflection. Served through axum, so one middleware stack handles the API key,
//! deadlines (`grpc-timeout`), the request framing check and the size cap's status code.

pub mod lerobot;
mod middleware;
pub mod pb;
mod policy;

pub use pb::FILE_DESCRIPTOR_SET;
#[cfg(test)]
pub(crate) use policy::act_request;
pub use policy::SERVICE_NAME;

use axum::middleware::from_fn_with_state;

use crate::transport::AppState;
use pb::policy_service_server::PolicyServiceServer;
use policy::PolicyGrpc;

/// The policy service and LeRobot's async-inference service, with health and reflection,
/// as one axum router.
pub fn router(
    app: AppState,
    health: tonic_health::pb::health_server::HealthServer<
        impl tonic_health::pb::health_server::Health,
    >,
) -> axum::Router {
    let policy = PolicyServiceServer::new(PolicyGrpc { app: app.clone() })
        .max_decoding_message_size(app.max_request_bytes);
    // grpcurl and most tools speak reflection v1; older ones only v1alpha.
    let reflection = || {
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
    };
    let v1 = reflection()
        .build_v1()
        .expect("the descriptor sets are valid");
    let v1alpha = reflection()
        .build_v1alpha()
        .expect("the descriptor sets are valid");
    tonic::service::Routes::new(policy)
        .add_service(lerobot::service(app.clone()))
        .add_service(health)
        .add_service(v1)
        .add_service(v1alpha)
        .prepare()
        .into_axum_router()
        .layer(from_fn_with_state(app, middleware::middleware))
}
