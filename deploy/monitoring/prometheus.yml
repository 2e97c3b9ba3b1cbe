# Prometheus: every cell's pinspect daemon, scraped at /metrics (service/web/metrics.py). The targets,
# with a `cell` and a `line` label each, are written from the Ansible inventory by
#   ansible-playbook -i inventory.yml monitoring.yml      (deploy/ansible; on the Prometheus host)
# Each box must serve the page on the cell network (pinspect_web_host: 0.0.0.0) and let this host in
# (pinspect_read_allow). Check with: promtool check config prometheus.yml
global:
  scrape_interval: 15s
  evaluation_interval: 15s

scrape_configs:
  - job_name: pinspect
    scrape_interval: 5s        # a cell cycles every few seconds: 5 s resolves a bad batch within a minute
    scrape_timeout: 3s
    metrics_path: /metrics
    file_sd_configs:
      - files: [/etc/prometheus/pinspect-targets.yml]
        refresh_interval: 1m
