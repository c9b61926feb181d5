# Envoy in front of the pods: ring-hash load balancing on the `x-session-id` header, for
# gRPC and HTTP. A pod that leaves takes only its own sessions off the ring; they restart
# cold on their new pod.
apiVersion: v1
kind: ConfigMap
metadata:
  name: vla-serve-router
data:
  envoy.yaml: |
    static_resources:
      listeners:
        - name: grpc
          address: { socket_address: { address: 0.0.0.0, port_value: 50051 } }
          filter_chains:
            - filters:
                - name: envoy.filters.network.http_connection_manager
                  typed_config:
                    "@type": type.googleapis.com/envoy.extensions.filters.network.http_connection_manager.v3.HttpConnectionManager
                    stat_prefix: grpc
                    codec_type: HTTP2
                    route_config:
                      virtual_hosts:
                        - name: vla
                          domains: ["*"]
                          routes:
                            - match: { prefix: "/" }
                              route:
                                cluster: vla_grpc
                                timeout: 0s
                                hash_policy:
                                  - header: { header_name: x-session-id }
                    http_filters:
                      - name: envoy.filters.http.router
                        typed_config:
                          "@type": type.googleapis.com/envoy.extensions.filters.http.router.v3.Router
        - name: http
          address: { socket_address: { address: 0.0.0.0, port_value: 8000 } }
          filter_chains:
            - filters:
                - name: envoy.filters.network.http_connection_manager
                  typed_config:
                    "@type": type.googleapis.com/envoy.extensions.filters.network.http_connection_manager.v3.HttpConnectionManager
                    stat_prefix: http
                    upgrade_configs:
                      - upgrade_type: websocket
                    route_config:
                      virtual_hosts:
                        - name: vla
                          domains: ["*"]
                          routes:
                            - match: { prefix: "/" }
                              route:
                                cluster: vla_http
                                timeout: 0s
                                hash_policy:
                                  - header: { header_name: x-session-id }
                    http_filters:
                      - name: envoy.filters.http.router
                        typed_config:
                          "@type": type.googleapis.com/envoy.extensions.filters.http.router.v3.Router
      clusters:
        - name: vla_grpc
          type: STRICT_DNS
          dns_refresh_rate: 2s
          lb_policy: RING_HASH
          typed_extension_protocol_options:
            envoy.extensions.upstreams.http.v3.HttpProtocolOptions:
              "@type": type.googleapis.com/envoy.extensions.upstreams.http.v3.HttpProtocolOptions
              explicit_http_config:
                http2_protocol_options: {}
          load_assignment:
            cluster_name: vla_grpc
            endpoints:
              - lb_endpoints:
                  - endpoint:
                      address:
                        socket_address: { address: vla-serve-pods, port_value: 50051 }
        - name: vla_http
          type: STRICT_DNS
          dns_refresh_rate: 2s
          lb_policy: RING_HASH
          load_assignment:
            cluster_name: vla_http
            endpoints:
              - lb_endpoints:
                  - endpoint:
                      address:
                        socket_address: { address: vla-serve-pods, port_value: 8000 }
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: vla-serve-router
  labels:
    app.kubernetes.io/name: vla-serve-router
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: vla-serve-router
  template:
    metadata:
      labels:
        app.kubernetes.io/name: vla-serve-router
    spec:
      containers:
        - name: envoy
          image: envoyproxy/envoy:v1.31-latest
          args: ["-c", "/etc/envoy/envoy.yaml"]
          ports:
            - containerPort: 50051
            - containerPort: 8000
          resources:
            requests:
              cpu: 500m
              memory: 256Mi
          volumeMounts:
            - name: config
              mountPath: /etc/envoy
              readOnly: true
      volumes:
        - name: config
          configMap:
            name: vla-serve-router
