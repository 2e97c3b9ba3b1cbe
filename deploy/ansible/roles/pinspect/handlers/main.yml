- name: Restart the daemon (systemd)
  ansible.builtin.systemd_service:
    name: pinspect.service
    state: restarted
    daemon_reload: true
  when: _pinspect_systemd
  listen: restart pinspect

- name: Restart the daemon (start-stop-daemon)
  ansible.builtin.include_tasks: start_stop_daemon.yml
  loop: [stop, start]
  loop_control:
    loop_var: _pinspect_action
  when: not _pinspect_systemd
  listen: restart pinspect
