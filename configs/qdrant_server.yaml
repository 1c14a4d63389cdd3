# The embeddings in a Qdrant server instead of the embedded store in RUN/store, for scenes
# that several machines query. Start one first, e.g. `docker run -p 6333:6333 qdrant/qdrant`;
# an API key comes from the LSVDB_QDRANT_API_KEY environment variable, not from this file.
#   lsvdb embed --settings configs/qdrant_server.yaml --sam-checkpoint sam_vit_h_4b8939.pth ...
store:
  backend: remote
  url: http://localhost:6333
  collection: gaussians
