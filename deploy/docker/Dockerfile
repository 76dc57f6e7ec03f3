# preco's one image: every role (coordinator, learner, actor, the CLI) from
# one binary. No base image to pull: build.sh stages a root filesystem
# (the release binary, the shared libraries ldd lists, CA certificates,
# name-service files, a non-root user) in ./rootfs, and this copies it
# onto an empty image.
FROM scratch
COPY rootfs/ /
# Folders the preco user writes (volumes mounted there take this owner).
COPY --chown=10001:10001 owned/ /
USER 10001:10001
WORKDIR /data
ENV HOME=/tmp
ENTRYPOINT ["/usr/local/bin/preco"]
CMD ["--help"]
