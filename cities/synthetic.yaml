# The embedded default: a synthetic city in Hong Kong's HK1980 Grid, written by
#   agloc synth --out data/synthetic --profile urbannav
# (make demo does that first). Paths are relative to this file. The simulator writes its own
# data/synthetic/city.yaml with the same content; this copy is what `make demo` builds from.
name: synthetic
crs: "EPSG:2326"
enu_origin: {lat: 22.3000, lon: 114.1710, h: 0.0}
als:
  tile_index: ../data/synthetic/als/index.geojson
  buffer_m: 100.0
  point_spacing_m: 0.2
  allowed_schemes: [file, https, s3]
sensors:
  profile: urbannav
  gnss: {source: fix, topic: /ublox_node/fix, rate_hz: 1.0}
sequences:
  - {name: seq01, bag: ../data/synthetic/bags/seq01.bag, split: eval}
release:
  version: 0.1.0
  output_root: ../data/releases
