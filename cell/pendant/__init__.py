"""The teach pendant: a browser UI served over HTTP that speaks the cell's Zenoh API
(``docs/pendant.md``)."""
