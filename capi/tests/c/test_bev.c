/* The ground projection from C: built with the system cc and run by capi/tests/capi.rs.
 * usage: test_bev CAMERA.toml MAPS.f32 GRID_H GRID_W FRAME_W FRAME_H OUT.bin
 * MAPS.f32 holds π then d (GRID_H · GRID_W floats each, as travpro_engine_infer writes them).
 * Checks the errors, reads the grid's info, projects, and writes the cost (int8), then π and d on
 * the ground (floats) to OUT.bin for the Rust side to compare with the CLI's files. Also checks
 * that CameraInfo intrinsics equal to the file's give the same costmap. Prints "ok" on success. */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include "check.h"

int main(int argc, char **argv) {
    CHECK(argc == 8, "usage: test_bev CAMERA MAPS GRID_H GRID_W FRAME_W FRAME_H OUT");
    uint32_t gh = (uint32_t)atoi(argv[3]), gw = (uint32_t)atoi(argv[4]);
    uint32_t fw = (uint32_t)atoi(argv[5]), fh = (uint32_t)atoi(argv[6]);
    size_t n = (size_t)gh * gw;
    float *maps = malloc(2 * n * sizeof(float));
    FILE *f = fopen(argv[2], "rb");
    CHECK(maps && f && fread(maps, sizeof(float), 2 * n, f) == 2 * n, "reading %s", argv[2]);
    fclose(f);

    /* errors: a missing file, a null out, a null handle */
    TravproBev *bad = NULL;
    int rc = travpro_bev_new("/nonexistent/camera.toml", NULL, fw, fh, &bad);
    CHECK(rc == TRAVPRO_ERR_ARGUMENT && bad == NULL, "missing camera file gave %d", rc);
    CHECK(strstr(travpro_last_error(), "camera.toml") != NULL, "message: %s", travpro_last_error());
    CHECK(travpro_bev_new(argv[1], NULL, fw, fh, NULL) == TRAVPRO_ERR_ARGUMENT, "null out");
    TravproBevInfo info;
    CHECK(travpro_bev_info(NULL, &info) == TRAVPRO_ERR_ARGUMENT, "null handle");

    TravproBev *b = NULL;
    rc = travpro_bev_new(argv[1], NULL, fw, fh, &b);
    CHECK(rc == TRAVPRO_OK && b != NULL, "bev_new gave %d", rc);
    CHECK(travpro_bev_info(b, &info) == TRAVPRO_OK, "info");
    CHECK(strcmp(travpro_bev_base_frame(b), "base_link") == 0, "base frame %s", travpro_bev_base_frame(b));
    size_t cells = (size_t)info.rows * info.cols;
    CHECK(cells > 0 && info.seen_cells > 0 && info.resolution > 0, "info");
    int8_t *cost = malloc(cells);
    float *bpi = malloc(cells * sizeof(float)), *bd = malloc(cells * sizeof(float));
    rc = travpro_bev_apply(b, maps, maps + n, gh, gw, bpi, bd, cost, cells - 1);
    CHECK(rc == TRAVPRO_ERR_CAPACITY, "short capacity gave %d", rc);
    rc = travpro_bev_apply(b, maps, maps + n, gh, gw, bpi, bd, cost, cells);
    CHECK(rc == TRAVPRO_OK, "apply gave %d", rc);

    /* the same intrinsics as a CameraInfo: the same costmap */
    double d[5] = {-0.1, 0.01, 0.0, 0.0, 0.0};
    TravproCameraInfo ci = {1280, 720, "plumb_bob", d, 5,
                            {900.0, 0.0, 640.0, 0.0, 900.0, 360.0, 0.0, 0.0, 1.0},
                            {900.0, 0.0, 640.0, 0.0, 0.0, 900.0, 360.0, 0.0, 0.0, 0.0, 1.0, 0.0}};
    TravproBev *b2 = NULL;
    CHECK(travpro_bev_new(argv[1], &ci, fw, fh, &b2) == TRAVPRO_OK, "with camera_info");
    int8_t *cost2 = malloc(cells);
    CHECK(travpro_bev_apply(b2, maps, maps + n, gh, gw, NULL, NULL, cost2, cells) == TRAVPRO_OK, "apply 2");
    CHECK(!memcmp(cost, cost2, cells), "camera_info equal to the file's gave another costmap");
    ci.d_len = 4;
    TravproBev *b3 = NULL;
    CHECK(travpro_bev_new(argv[1], &ci, fw, fh, &b3) == TRAVPRO_ERR_ARGUMENT && b3 == NULL, "bad D");
    CHECK(strstr(travpro_last_error(), "5 coefficients") != NULL, "message: %s", travpro_last_error());

    FILE *o = fopen(argv[7], "wb");
    CHECK(o && fwrite(cost, 1, cells, o) == cells && fwrite(bpi, sizeof(float), cells, o) == cells &&
              fwrite(bd, sizeof(float), cells, o) == cells,
          "writing %s", argv[7]);
    fclose(o);
    travpro_bev_free(b);
    travpro_bev_free(b2);
    travpro_bev_free(NULL);
    printf("ok\n");
    return 0;
}
