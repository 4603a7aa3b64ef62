# The teach pendant (area: pendant; loaded by cell.pendant.config.load_pendant_config).
# Its HTTP port is the service's `pendant.port` in cell.yaml (`cell serve --pendant-port P`).
# Keys are checked: an unknown key is an error. Units: m, rad, s; pixels for images.
host: 127.0.0.1               # loopback only by default: the pendant commands a robot
allowed_hosts: [127.0.0.1, localhost, "::1"]  # Host header names answered (DNS rebinding): others get 403
zenoh_timeout_s: 5.0          # per query from the pendant server to the service
teach_timeout_s: 30.0         # teach queries localise the object first
sse_keepalive_s: 1.0          # comment line on idle event streams (proxies close silent ones; a dead peer shows up on write)
stream_user_timeout_s: 3.0    # TCP_USER_TIMEOUT of the pendant's connections: unacknowledged data this long closes the stream
max_body_bytes: 65536         # larger HTTP request bodies are refused (413), from the header and while reading
max_connections: 64           # concurrent HTTP connections; more are answered 503
max_drafts: 16                # unaccepted teach previews kept per server (oldest dropped)
heartbeat_interval_s: 0.5     # pendant/heartbeat to the service while a logged-in event stream is open
login:
  enabled: true               # false: no login (loopback only, unless `cell serve --insecure`)
  users_file: ../out/pendant-users   # `cell pendant-user add NAME` writes it
  session_max_age_s: 43200    # a login lasts at most this long (12 h); the server forgets all on restart
  cookie_name: pendant_session
  min_password_length: 8
  max_failures: 5             # failed logins of one name from one client address within failure_window_s ...
  failure_window_s: 60.0      # ... lock that pair out (429) for the rest of the window, without running scrypt
  scrypt_n: 131072            # hashlib.scrypt cost for new entries (2^17, r 8, p 1: 128 MiB, OWASP's minimum)
  scrypt_r: 8
  scrypt_p: 1
teach:
  min_approach_angle: 0.2618  # approach must be at least this far from the surface tangent plane [rad] (15 deg)
  default_radius: 0.02        # contact-region radius offered on the page [m]
  max_radius: 0.08            # largest contact-region radius accepted [m]
view:
  model_points: 3000          # object samples sent to the 3-D view
