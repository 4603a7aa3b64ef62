# cell.yaml for the container (docker/compose.yaml): config/cell.yaml with these keys replaced
# (cell.config: `extends` merges mappings key by key). Paths resolve against the file naming them.
extends: ../config/cell.yaml
bus:
  mode: client                  # a client of the zenohd router (docker/compose.yaml)
  connect: [tcp/zenohd:7447]
db: /data/cell.db               # the container's data volume
auth:
  enabled: true                 # Zenoh user/password authentication + access control
  dictionary_file: /run/secrets/zenoh_credentials  # the router's dictionary: the service verifies request proofs with it
  password_file: /run/secrets/cell_password  # the service's principal on the router
