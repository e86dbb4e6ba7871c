# PostgreSQL from Debian's packages, for where the compose file's postgres image cannot be
# pulled (no registry reachable): the same environment variables and data folder as that
# image (POSTGRES_USER, POSTGRES_DB, POSTGRES_PASSWORD; /var/lib/postgresql/data).
# scripts/images.sh builds it on its base, which carries the postgresql package.
ARG BASE
FROM ${BASE}
RUN mkdir -p /var/lib/postgresql/data && chown -R postgres:postgres /var/lib/postgresql \
    && chmod 700 /var/lib/postgresql/data
COPY --chmod=755 scripts/images/postgres-entrypoint.sh /usr/local/bin/postgres-entrypoint
USER postgres
# PGHOST: where the server puts its socket, for pg_isready and psql in the container.
ENV PGDATA=/var/lib/postgresql/data PGHOST=/tmp
EXPOSE 5432
ENTRYPOINT ["postgres-entrypoint"]
