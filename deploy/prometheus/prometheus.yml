# Prometheus scrape configuration for boneset (checked by `promtool check config` in
# tests/metrics_promtool.rs). Two jobs: the replicas of deploy/kubernetes/postgres, and the
# compose service of deploy/compose.yaml. Keep whichever applies.
global:
  scrape_interval: 30s
  evaluation_interval: 30s

rule_files:
  - boneset-rules.yml

scrape_configs:
  - job_name: boneset
    metrics_path: /metrics
    # Every replica of deploy/kubernetes/postgres through its headless Service
    # (45-metrics-service.yaml): one A record per ready pod. (Kubernetes service discovery
    # would do as well; Debian's Prometheus is built without it, and this file is checked
    # with Debian's promtool.)
    dns_sd_configs:
      - names: [boneset-metrics.boneset.svc.cluster.local]
        type: A
        port: 8080
        refresh_interval: 30s

  - job_name: boneset-compose
    metrics_path: /metrics
    static_configs:
      - targets: ["boneset:8080"]
