/* dstcalib wire contract (C view of the Rust crate ipc_schemas).
 *
 * Kept in step with ipc_schemas/src/lib.rs by a test that compiles a C file against this
 * header with gcc and compares every size, alignment and offset (ipc_schemas/tests/c_layout.rs).
 * Services are named "dstcalib/<rig>/<stream>" and carry one of these headers as the iceoryx2
 * user header with the slice payload named beside it. Every header's schema_version must equal
 * DSTCALIB_SCHEMA_VERSION; the iceoryx2 type names end in "/v1" and change with it.
 */
#ifndef DSTCALIB_H
#define DSTCALIB_H

#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define DSTCALIB_SCHEMA_VERSION 1u
#define DSTCALIB_MAX_SCAN_POINTS 300000u
#define DSTCALIB_MAX_IMAGE_SIDE 8192u
#define DSTCALIB_MAX_IMAGE_BYTES (3u * 2048u * 1550u)
#define DSTCALIB_MAX_DEPTH_PIXELS (2048u * 1550u)
#define DSTCALIB_REASON_BYTES 160

#define DSTCALIB_ENCODING_RGB8 1u
#define DSTCALIB_DEPTH_RELATIVE 1u
#define DSTCALIB_DEPTH_METRIC 2u
#define DSTCALIB_DEPTH_TRUTH 3u
#define DSTCALIB_STATUS_OK 0u
#define DSTCALIB_STATUS_UNUSABLE 1u
#define DSTCALIB_STATE_WARMING_UP 0u
#define DSTCALIB_STATE_CONVERGED 1u
#define DSTCALIB_STATE_DEGRADED 2u
#define DSTCALIB_STATE_REFUSED 3u

/* The name of a dstcalib_extrinsic state, as dstcalib's logs and JSON spell it
 * (ipc_schemas::state_text). */
static inline const char *dstcalib_state_text(uint32_t state) {
    switch (state) {
    case DSTCALIB_STATE_WARMING_UP: return "warming up";
    case DSTCALIB_STATE_CONVERGED: return "converged";
    case DSTCALIB_STATE_DEGRADED: return "degraded";
    case DSTCALIB_STATE_REFUSED: return "refused";
    default: return "unknown state";
    }
}

/* iceoryx2 type name "dstcalib/PointXYZI/v1". LiDAR frame, metres. */
typedef struct dstcalib_point_xyzi {
    float x;
    float y;
    float z;
    float intensity;
} dstcalib_point_xyzi;

/* "lidar/scan": user header "dstcalib/ScanHeader/v1", payload dstcalib_point_xyzi[point_count]. */
typedef struct dstcalib_scan_header {
    uint32_t schema_version;
    uint32_t sensor_id;
    uint64_t seq; /* equal to the seq of the image it pairs with */
    int64_t stamp_ns;
    uint32_t point_count;
    uint32_t reserved;
} dstcalib_scan_header;

/* "camera/image": user header "dstcalib/ImageHeader/v1", payload uint8_t[stride * height]. */
typedef struct dstcalib_image_header {
    uint32_t schema_version;
    uint32_t sensor_id;
    uint64_t seq;
    int64_t stamp_ns;
    uint32_t width;
    uint32_t height;
    uint32_t stride;
    uint32_t encoding;
    double fx;
    double fy;
    double cx;
    double cy;
    double distortion[5]; /* OpenCV k1 k2 p1 p2 k3 */
} dstcalib_image_header;

/* "depth/relative", "depth/metric", "sim/depth": "dstcalib/DepthHeader/v1", payload float[width * height]
 * ("sim/depth": 2 * width * height: exact depth, then object ids). */
typedef struct dstcalib_depth_header {
    uint32_t schema_version;
    uint32_t sensor_id;
    uint64_t seq;
    int64_t stamp_ns;
    uint32_t width;
    uint32_t height;
    uint32_t kind;
    uint32_t status;
    uint32_t anchors;
    uint32_t points_in_view;
    double heldout_abs_rel;
    uint64_t extrinsic_seq;
    double fx; /* the undistorted pinhole camera of the map */
    double fy;
    double cx;
    double cy;
    uint8_t reason[DSTCALIB_REASON_BYTES];
} dstcalib_depth_header;

/* "depth/cloud": "dstcalib/CloudHeader/v1", payload dstcalib_point_xyzi[point_count] (camera frame). */
typedef struct dstcalib_cloud_header {
    uint32_t schema_version;
    uint32_t sensor_id;
    uint64_t seq;
    int64_t stamp_ns;
    uint32_t point_count;
    uint32_t status;
    uint32_t points_in_view;
    uint32_t reserved;
    double heldout_abs_rel;
    uint8_t reason[DSTCALIB_REASON_BYTES];
} dstcalib_cloud_header;

/* "calib/extrinsic": payload "dstcalib/Extrinsic/v1" (fixed size, no slice). */
typedef struct dstcalib_extrinsic {
    uint32_t schema_version;
    uint32_t state;
    uint64_t seq;
    int64_t stamp_ns;
    double quaternion_wxyz[4]; /* camera_from_lidar rotation, w >= 0 */
    double translation_m[3];
    double spread_rotation_deg[3];
    double spread_translation_m[3];
    uint32_t frames_used;
    uint32_t frames_skipped;
    uint8_t reason[DSTCALIB_REASON_BYTES];
} dstcalib_extrinsic;

/* "learned/frame": "dstcalib/LearnedHeader/v1", empty payload; published by the infer stage
 * when a learned module is loaded: the module's estimate for frame `seq` (camera_from_lidar). */
typedef struct dstcalib_learned_header {
    uint32_t schema_version;
    uint32_t status; /* DSTCALIB_STATUS_OK, or UNUSABLE with the reason */
    uint64_t seq;
    int64_t stamp_ns;
    uint64_t extrinsic_seq; /* the calib/extrinsic seq it was evaluated at (0: initial guess) */
    double at_quaternion_wxyz[4]; /* where the module rendered the LiDAR */
    double at_translation_m[3];
    double quaternion_wxyz[4]; /* the module's estimate T* = dT * T_at */
    double translation_m[3];
    double score; /* self-consistency in (0, 1] */
    double inference_ms;
    uint8_t reason[DSTCALIB_REASON_BYTES];
} dstcalib_learned_header;

/* dstcalib_path_estimates.pathway / .published */
#define DSTCALIB_PATH_PE 0u
#define DSTCALIB_PATH_SB_STAR 1u
#define DSTCALIB_PATH_PE_SB_STAR 2u
/* dstcalib_path_estimates.agreement */
#define DSTCALIB_PATHS_NOT_COMPARED 0u
#define DSTCALIB_PATHS_AGREE 1u
#define DSTCALIB_PATHS_DISAGREE 2u

/* "calib/paths": payload "dstcalib/PathEstimates/v1" (fixed size, no slice), one per window
 * beside calib/extrinsic (same seq) when a learned module runs: each path's estimate, their
 * disagreement, and which one the window's result is. */
typedef struct dstcalib_path_estimates {
    uint32_t schema_version;
    uint32_t pathway;
    uint64_t seq;
    int64_t stamp_ns;
    uint32_t published;
    uint32_t agreement;
    uint32_t sb_star_valid;
    uint32_t geometric_valid;
    double sb_star_quaternion_wxyz[4];
    double sb_star_translation_m[3];
    double sb_star_spread_rotation_deg[3];
    double sb_star_spread_translation_m[3];
    double geometric_quaternion_wxyz[4];
    double geometric_translation_m[3];
    double geometric_spread_rotation_deg[3];
    double geometric_spread_translation_m[3];
    double disagreement_rotation_deg[3];
    double disagreement_translation_m[3];
    double evaluate_at_quaternion_wxyz[4]; /* where infer evaluates the next frames */
    double evaluate_at_translation_m[3];
    uint32_t frames_estimated;
    uint32_t frames_refused;
    double sb_ms_per_frame;
    uint8_t reason[DSTCALIB_REASON_BYTES];
} dstcalib_path_estimates;

#ifdef __cplusplus
}
#endif

#endif /* DSTCALIB_H */
