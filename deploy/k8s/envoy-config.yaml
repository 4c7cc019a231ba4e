# Episode affinity for unary Plan calls: the Python client sends every call of an episode with
# the metadata header `skilldiffuser-episode: <episode id>`, and Envoy hashes that header onto a
# ring of the replicas (consistent hashing: adding or removing a replica moves only ~1/N of the
# episodes). Calls without the header (GetPolicyInfo, health, PlanStream) go to any replica.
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
                # PlanStream episodes live as long as their stream.
                stream_idle_timeout: 600s
                route_config:
                  virtual_hosts:
                    - name: skilldiffuser
                      domains: ["*"]
                      routes:
                        - match: { prefix: "/" }
                          route:
                            cluster: skilldiffuser
                            timeout: 0s
                            hash_policy:
                              - header: { header_name: skilldiffuser-episode }
                http_filters:
                  - name: envoy.filters.http.router
                    typed_config:
                      "@type": type.googleapis.com/envoy.extensions.filters.http.router.v3.Router
  clusters:
    - name: skilldiffuser
      type: STRICT_DNS
      dns_refresh_rate: 5s
      lb_policy: RING_HASH
      typed_extension_protocol_options:
        envoy.extensions.upstreams.http.v3.HttpProtocolOptions:
          "@type": type.googleapis.com/envoy.extensions.upstreams.http.v3.HttpProtocolOptions
          explicit_http_config: { http2_protocol_options: {} }
      load_assignment:
        cluster_name: skilldiffuser
        endpoints:
          - lb_endpoints:
              - endpoint:
                  address: { socket_address: { address: skilldiffuser-replicas, port_value: 50051 } }
      # Only replicas that report SERVING get episodes.
      health_checks:
        - timeout: 2s
          interval: 5s
          unhealthy_threshold: 2
          healthy_threshold: 1
          grpc_health_check: {}
admin:
  address: { socket_address: { address: 127.0.0.1, port_value: 9901 } }
