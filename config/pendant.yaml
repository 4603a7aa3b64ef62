# The teach pendant (area: pendant; loaded by cell.pendant.config.load_pendant_config).
# Its HTTP port is the service's `pendant.port` in cell.yaml (`cell serve --pendant-port P`).
# Keys are checked: an unknown key is an error. Units: m, rad, s; pixels for images.
host: 127.0.0.1               # loopback only by default: the pendant commands a robot
zenoh_timeout_s: 5.0          # per query from the pendant server to the service
teach_timeout_s: 30.0         # teach queries localise the object first
sse_keepalive_s: 10.0         # comment line on idle event streams (proxies close silent ones)
max_body_bytes: 65536         # larger HTTP request bodies are refused
max_drafts: 16                # unaccepted teach previews kept per server (oldest dropped)
teach:
  min_approach_angle: 0.2618  # approach must be at least this far from the surface tangent plane [rad] (15 deg)
  default_radius: 0.02        # contact-region radius offered on the page [m]
  max_radius: 0.08            # largest contact-region radius accepted [m]
view:
  model_points: 3000          # object samples sent to the 3-D view
