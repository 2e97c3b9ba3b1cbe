# _pinspect_window: the next pinspect_rollout_cycles cycles of the part at _pinspect_version, from /metrics
# (rejects, reject_rate, and whether READY showed after them); waits for the daemon to run that version first.
- name: "Wait for cycles of {{ pinspect_new.part }} v{{ _pinspect_version }}"
  ansible.builtin.uri:
    url: "{{ _pinspect_metrics_url }}"
    return_content: true
  register: _pinspect_start
  until: >-
    _pinspect_start.status | default(0) == 200
    and (_pinspect_start.content | pinspect_metrics).bundles[pinspect_new.part] | default(none) == _pinspect_version | int
  retries: "{{ (pinspect_rollout_timeout_s | int / 0.5) | int }}"
  delay: 0.5

- name: "Wait for {{ pinspect_rollout_cycles }} more cycles"
  ansible.builtin.uri:
    url: "{{ _pinspect_metrics_url }}"
    return_content: true
  register: _pinspect_end
  until: >-
    _pinspect_end.status | default(0) == 200
    and (_pinspect_end.content | pinspect_metrics).cycles
    >= (_pinspect_start.content | pinspect_metrics).cycles + pinspect_rollout_cycles | int
  retries: "{{ (pinspect_rollout_timeout_s | int / 0.5) | int }}"
  delay: 0.5

# READY is off during each cycle: a box that keeps cycling is fine if it shows READY between two
- name: Wait for READY between cycles
  ansible.builtin.uri:
    url: "{{ _pinspect_metrics_url }}"
    return_content: true
  register: _pinspect_ready
  until: _pinspect_ready.status | default(0) == 200 and (_pinspect_ready.content | pinspect_metrics).ready == 1
  retries: "{{ (pinspect_rollout_ready_timeout_s | int / 0.2) | int }}"
  delay: 0.2
  failed_when: false

- name: The window
  ansible.builtin.set_fact:
    _pinspect_window: >-
      {{ (_pinspect_end.content | pinspect_metrics) | pinspect_window(_pinspect_start.content | pinspect_metrics)
         | combine({'ready': _pinspect_ready is succeeded and _pinspect_ready.content is defined
                             and (_pinspect_ready.content | pinspect_metrics).ready == 1}) }}
