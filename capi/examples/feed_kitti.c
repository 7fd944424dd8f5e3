/* Feeds KITTI frames into a running dstcalib pipeline (deploy with ingest disabled) through
 * the C ABI and prints the calibration it gets back.
 *
 *   feed_kitti PREFIX RIG FRAMES_DIR N RATE_HZ FX FY CX CY TIMEOUT_S
 *
 * FRAMES_DIR holds NNNNNNNNNN.bin (KITTI velodyne: float32 x y z reflectance) and
 * NNNNNNNNNN.ppm (binary P6 RGB, the rectified camera image) for frames 0..N-1. Exits 0 once
 * an estimate arrived (any state; printed with its verdict), 1 on error or timeout.
 */
#define _POSIX_C_SOURCE 200809L
#include "dstcalib_capi.h"

#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

static int64_t monotonic_ns(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (int64_t)t.tv_sec * 1000000000 + t.tv_nsec;
}

static int fail(const char *what) {
    fprintf(stderr, "feed_kitti: %s: %s\n", what, dstcalib_last_error());
    return 1;
}

/* Reads a P6 PPM header; the pixels follow at the returned offset. */
static long ppm_header(FILE *f, unsigned *w, unsigned *h) {
    unsigned maxval;
    if (fscanf(f, "P6 %u %u %u", w, h, &maxval) != 3 || maxval != 255) return -1;
    fgetc(f); /* the single whitespace after maxval */
    return ftell(f);
}

int main(int argc, char **argv) {
    if (argc != 11) {
        fprintf(stderr, "usage: feed_kitti PREFIX RIG FRAMES_DIR N RATE_HZ FX FY CX CY TIMEOUT_S\n");
        return 2;
    }
    const char *prefix = argv[1], *rig = argv[2], *dir = argv[3];
    int n = atoi(argv[4]);
    double rate = atof(argv[5]), fx = atof(argv[6]), fy = atof(argv[7]), cx = atof(argv[8]), cy = atof(argv[9]);
    double timeout_s = atof(argv[10]);
    if (dstcalib_schema_version() != DSTCALIB_SCHEMA_VERSION) {
        fprintf(stderr, "feed_kitti: library schema %u, header %u\n", dstcalib_schema_version(), DSTCALIB_SCHEMA_VERSION);
        return 1;
    }
    dstcalib_node *node;
    if (dstcalib_node_create(prefix, rig, "feed_kitti", &node) != DSTCALIB_OK) return fail("node");
    dstcalib_scan_publisher *scans;
    dstcalib_image_publisher *images;
    dstcalib_extrinsic_subscriber *estimates;
    if (dstcalib_scan_publisher_create(node, 200000, &scans) != DSTCALIB_OK) return fail("scan publisher");
    if (dstcalib_image_publisher_create(node, 3 * 1242 * 375, &images) != DSTCALIB_OK) return fail("image publisher");
    if (dstcalib_extrinsic_subscriber_create(node, &estimates) != DSTCALIB_OK) return fail("extrinsic subscriber");
    dstcalib_paths_subscriber *paths;
    if (dstcalib_paths_subscriber_create(node, &paths) != DSTCALIB_OK) return fail("paths subscriber");

    char path[4096];
    int sent = 0;
    for (int i = 0; i < n; i++) {
        /* The scan: loan a sample of the file's point count, read the file straight into it. */
        snprintf(path, sizeof path, "%s/%010d.bin", dir, i);
        FILE *f = fopen(path, "rb");
        if (!f) { fprintf(stderr, "feed_kitti: cannot open %s\n", path); return 1; }
        fseek(f, 0, SEEK_END);
        long bytes = ftell(f);
        fseek(f, 0, SEEK_SET);
        uint32_t points = (uint32_t)(bytes / (long)sizeof(dstcalib_point_xyzi));
        dstcalib_scan_header *sh;
        dstcalib_point_xyzi *pts;
        if (dstcalib_scan_loan(scans, points, &sh, &pts) != DSTCALIB_OK) return fail("scan loan");
        if (fread(pts, sizeof *pts, points, f) != points) { fprintf(stderr, "feed_kitti: short read %s\n", path); return 1; }
        fclose(f);
        int64_t stamp = monotonic_ns();
        sh->schema_version = DSTCALIB_SCHEMA_VERSION;
        sh->seq = (uint64_t)i;
        sh->stamp_ns = stamp;
        sh->point_count = points;

        /* The image: the same seq pairs it with the scan. */
        snprintf(path, sizeof path, "%s/%010d.ppm", dir, i);
        f = fopen(path, "rb");
        unsigned w, h;
        if (!f || ppm_header(f, &w, &h) < 0) { fprintf(stderr, "feed_kitti: bad PPM %s\n", path); return 1; }
        dstcalib_image_header *ih;
        uint8_t *px;
        if (dstcalib_image_loan(images, 3 * w * h, &ih, &px) != DSTCALIB_OK) return fail("image loan");
        if (fread(px, 1, 3 * w * h, f) != 3 * w * h) { fprintf(stderr, "feed_kitti: short read %s\n", path); return 1; }
        fclose(f);
        ih->schema_version = DSTCALIB_SCHEMA_VERSION;
        ih->seq = (uint64_t)i;
        ih->stamp_ns = stamp;
        ih->width = w;
        ih->height = h;
        ih->stride = 3 * w;
        ih->encoding = DSTCALIB_ENCODING_RGB8;
        ih->fx = fx; ih->fy = fy; ih->cx = cx; ih->cy = cy;
        if (dstcalib_scan_send(scans) < 0) return fail("scan send");
        if (dstcalib_image_send(images) < 0) return fail("image send");
        sent++;
        if (dstcalib_wait_ms(node, (uint32_t)(1000.0 / rate)) == DSTCALIB_TERMINATE) break;
    }
    printf("sent %d frames\n", sent);
    fflush(stdout);

    dstcalib_extrinsic e;
    int64_t deadline = monotonic_ns() + (int64_t)(timeout_s * 1e9);
    int got = 0;
    while (monotonic_ns() < deadline) {
        int r = dstcalib_extrinsic_latest(estimates, &e);
        if (r < 0) return fail("extrinsic");
        if (r == DSTCALIB_OK && e.schema_version == DSTCALIB_SCHEMA_VERSION) { got = 1; break; }
        if (dstcalib_wait_ms(node, 100) == DSTCALIB_TERMINATE) break;
    }
    if (!got) { fprintf(stderr, "feed_kitti: no estimate within %.0f s\n", timeout_s); return 1; }
    const char *state = dstcalib_state_text(e.state);
    char reason[DSTCALIB_REASON_BYTES + 1];
    memcpy(reason, e.reason, DSTCALIB_REASON_BYTES);
    reason[DSTCALIB_REASON_BYTES] = 0;
    printf("window %llu %s frames %u\n", (unsigned long long)e.seq, state, e.frames_used);
    printf("quaternion_wxyz %.9f %.9f %.9f %.9f\n", e.quaternion_wxyz[0], e.quaternion_wxyz[1], e.quaternion_wxyz[2], e.quaternion_wxyz[3]);
    printf("translation_m %.6f %.6f %.6f\n", e.translation_m[0], e.translation_m[1], e.translation_m[2]);
    printf("spread_rotation_deg %.4f %.4f %.4f\n", e.spread_rotation_deg[0], e.spread_rotation_deg[1], e.spread_rotation_deg[2]);
    printf("reason %s\n", reason);

    /* The learned path of the same window, when the pipeline runs a module (calib/paths). */
    dstcalib_path_estimates pe;
    int have_paths = 0;
    for (int k = 0; k < 20 && !have_paths; k++) {
        int r = dstcalib_paths_latest(paths, &pe);
        if (r < 0) return fail("paths");
        have_paths = r == DSTCALIB_OK && pe.schema_version == DSTCALIB_SCHEMA_VERSION && pe.seq >= e.seq;
        if (!have_paths && dstcalib_wait_ms(node, 100) == DSTCALIB_TERMINATE) break;
    }
    if (have_paths && pe.sb_star_valid) {
        memcpy(reason, pe.reason, DSTCALIB_REASON_BYTES);
        printf("learned window %llu frames %u refused %u sb_ms %.2f published %s agreement %u\n",
               (unsigned long long)pe.seq, pe.frames_estimated, pe.frames_refused, pe.sb_ms_per_frame,
               pe.published == DSTCALIB_PATH_PE_SB_STAR ? "pe-sb-star" : pe.published == DSTCALIB_PATH_SB_STAR ? "sb-star" : "pe",
               pe.agreement);
        printf("learned_quaternion_wxyz %.9f %.9f %.9f %.9f\n", pe.sb_star_quaternion_wxyz[0], pe.sb_star_quaternion_wxyz[1],
               pe.sb_star_quaternion_wxyz[2], pe.sb_star_quaternion_wxyz[3]);
        printf("learned_translation_m %.6f %.6f %.6f\n", pe.sb_star_translation_m[0], pe.sb_star_translation_m[1],
               pe.sb_star_translation_m[2]);
        printf("learned_reason %s\n", reason);
    } else {
        printf("learned none\n");
    }
    dstcalib_paths_subscriber_destroy(paths);

    dstcalib_extrinsic_subscriber_destroy(estimates);
    dstcalib_image_publisher_destroy(images);
    dstcalib_scan_publisher_destroy(scans);
    dstcalib_node_destroy(node);
    return 0;
}
