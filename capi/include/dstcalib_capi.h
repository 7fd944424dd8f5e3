/* dstcalib C ABI (capi/, libdstcalib_capi.so / .a): feed a running dstcalib pipeline from a
 * C or C++ stack over iceoryx2 0.10 shared memory, and read the calibration back.
 *
 *   dstcalib_node *node;            dstcalib_node_create("dstcalib_front_", "front", "my_stack", &node);
 *   dstcalib_scan_publisher *scans; dstcalib_scan_publisher_create(node, 300000, &scans);
 *   dstcalib_scan_header *h; dstcalib_point_xyzi *pts;
 *   dstcalib_scan_loan(scans, n, &h, &pts);   // shared memory: write in place, no copy after
 *   ... fill h (schema_version, seq, stamp_ns, point_count = n) and pts[0..n) ...
 *   dstcalib_scan_send(scans);
 *   (the same for images with dstcalib_image_*: seq equal to the scan's seq pairs them)
 *   dstcalib_extrinsic e; if (dstcalib_extrinsic_latest(sub, &e) == DSTCALIB_OK && e.state == DSTCALIB_STATE_CONVERGED) ...
 *
 * Every call returns DSTCALIB_OK (0), a positive informational code, or a negative error;
 * dstcalib_last_error() then says what went wrong. The prefix and rig must be those of the
 * pipeline's deploy file ([pipeline] prefix, rig). Threads: a node and every handle made
 * from it belong to the thread that created them (iceoryx2's ipc service is single-threaded:
 * its reference counts are not atomic); a stack with a scan thread and an image thread opens
 * one node per thread. Stamp samples with CLOCK_MONOTONIC for
 * `dstcalib status` to report latencies. Example: capi/examples/feed_kitti.c.
 */
#ifndef DSTCALIB_CAPI_H
#define DSTCALIB_CAPI_H

#include "dstcalib.h"

#ifdef __cplusplus
extern "C" {
#endif

#define DSTCALIB_OK 0
#define DSTCALIB_NO_DATA 1   /* dstcalib_extrinsic_latest: nothing new */
#define DSTCALIB_TERMINATE 2 /* dstcalib_wait_ms: SIGINT/SIGTERM arrived */
#define DSTCALIB_E_ARG (-1)
#define DSTCALIB_E_IPC (-2)
#define DSTCALIB_E_STATE (-3)
#define DSTCALIB_E_PANIC (-4)

typedef struct DstcalibNode dstcalib_node;
typedef struct DstcalibScanPublisher dstcalib_scan_publisher;
typedef struct DstcalibImagePublisher dstcalib_image_publisher;
typedef struct DstcalibExtrinsicSubscriber dstcalib_extrinsic_subscriber;
typedef struct DstcalibPathsSubscriber dstcalib_paths_subscriber;

const char *dstcalib_last_error(void);
uint32_t dstcalib_schema_version(void);

int dstcalib_node_create(const char *prefix, const char *rig, const char *name, dstcalib_node **out);
void dstcalib_node_destroy(dstcalib_node *node);
int dstcalib_wait_ms(const dstcalib_node *node, uint32_t ms);

int dstcalib_scan_publisher_create(const dstcalib_node *node, uint32_t max_points, dstcalib_scan_publisher **out);
int dstcalib_scan_loan(dstcalib_scan_publisher *p, uint32_t points, dstcalib_scan_header **header,
                       dstcalib_point_xyzi **payload);
int dstcalib_scan_send(dstcalib_scan_publisher *p); /* >= 0: subscribers reached */
void dstcalib_scan_publisher_destroy(dstcalib_scan_publisher *p);

int dstcalib_image_publisher_create(const dstcalib_node *node, uint32_t max_bytes, dstcalib_image_publisher **out);
int dstcalib_image_loan(dstcalib_image_publisher *p, uint32_t bytes, dstcalib_image_header **header,
                        uint8_t **payload);
int dstcalib_image_send(dstcalib_image_publisher *p);
void dstcalib_image_publisher_destroy(dstcalib_image_publisher *p);

int dstcalib_extrinsic_subscriber_create(const dstcalib_node *node, dstcalib_extrinsic_subscriber **out);
int dstcalib_extrinsic_latest(const dstcalib_extrinsic_subscriber *s, dstcalib_extrinsic *out);
void dstcalib_extrinsic_subscriber_destroy(dstcalib_extrinsic_subscriber *s);

/* calib/paths (with a learned module in the pipeline): each window's SB* and geometric
 * estimates, their disagreement and which one was published. DSTCALIB_NO_DATA: none newer. */
int dstcalib_paths_subscriber_create(const dstcalib_node *node, dstcalib_paths_subscriber **out);
int dstcalib_paths_latest(const dstcalib_paths_subscriber *s, dstcalib_path_estimates *out);
void dstcalib_paths_subscriber_destroy(dstcalib_paths_subscriber *s);

#ifdef __cplusplus
}
#endif

#endif
